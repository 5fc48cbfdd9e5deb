"""A sweep's report: the Pareto front, the per-point summary, the ``--json`` report, the
text table and the plots."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

from .study import params_key, read_trials
from .sweep_spec import METRICS, TRIAL_KEYS, fmt_value


def pareto_front(rows: Sequence[dict[str, Any]]) -> list[int]:
    """Trial numbers not dominated in (success rate up, measured slip rate down)."""
    pts = [(r["number"], r["success_rate"], r["slip_rate_measured"]) for r in rows
           if r["success_rate"] is not None and r["slip_rate_measured"] is not None]
    front = []
    for n, s, p in pts:
        if not any((s2 >= s and p2 <= p) and (s2 > s or p2 < p) for _, s2, p2 in pts):
            front.append(n)
    return sorted(front)


def summarize(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per point (one set of parameter values): the seeds and each figure's mean ± sd over
    them (sample sd; None with one seed)."""
    import numpy as np

    groups: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault(params_key(r["params"]), []).append(r)
    out = []
    for rs in groups.values():
        entry: dict[str, Any] = {"params": rs[0]["params"], "seeds": sorted(r["seed"] for r in rs), "n": len(rs)}
        for k in METRICS:
            vals = [float(r[k]) for r in rs if r[k] is not None]
            entry[k] = {"mean": float(np.mean(vals)) if vals else None,
                        "sd": float(np.std(vals, ddof=1)) if len(vals) > 1 else None}
        out.append(entry)
    out.sort(key=lambda e: [(_sortable(e["params"][k])) for k in sorted(e["params"])])
    return out


def _sortable(v: Any) -> tuple[int, Any]:
    return (0, float(v)) if isinstance(v, (int, float)) and not isinstance(v, bool) else (1, str(v))


def sweep_report(study, storage: str) -> dict[str, Any]:
    """The ``--json`` report of a study (issue 14): its complete trials, the Pareto front, the summary."""
    name = study if isinstance(study, str) else study.study_name
    rows = [r for r in read_trials(storage, name) if r["state"] == "COMPLETE"]
    trials = [{k: r[k] for k in TRIAL_KEYS} for r in rows]
    return {"study": name, "storage": storage, "trials": trials, "pareto": pareto_front(rows),
            "summary": summarize(rows)}


def format_sweep(res: dict[str, Any]) -> str:
    """A table of the complete trials, the Pareto front and the per-point means."""
    def f(v: Any, fmt: str) -> str:
        return "—" if v is None else format(v, fmt)

    lines = [f"study {res['study']} in {res['storage']}: {len(res['trials'])} complete trial(s)"]
    run = res.get("run")
    if run:
        extra = (f", {run['failed']} failed" if run["failed"] else "") + (
            f", {run['running_elsewhere']} running in another sweep" if run.get("running_elsewhere") else "")
        lines.append(f"this run: {run['ran']} trial(s) run{extra} in {run['wall_s']:.1f} s"
                     + ("" if run["ran"] or run["failed"] else " (nothing left to run)"))
        for e in run["errors"][:5]:
            lines.append(f"  trial {e['number']} failed: {e['error'].splitlines()[-1] if e['error'] else ''} (log {e['log']})")
    texts = {t["number"]: ", ".join(f"{k}={fmt_value(v)}" for k, v in t["params"].items()) for t in res["trials"]}
    w = min(60, max([len("params"), *map(len, texts.values())]))
    lines.append(f"{'#':>4} {'params':{w}} {'seed':>4} {'success':>8} {'slip':>7} {'slip°':>6} {'path m':>7} "
                 f"{'pitch°':>6} {'roll°':>6} {'wall s':>7}  agent")
    front = set(res["pareto"])
    for t in res["trials"]:
        lines.append(f"{t['number']:>4} {texts[t['number']]:{w}.{w}} {t['seed']:>4} {f(t['success_rate'], '.0%'):>8} "
                     f"{f(t['slip_rate_measured'], '.4f'):>7} {f(t['slip_angle_measured_deg'], '.2f'):>6} "
                     f"{f(t['path_length_m'], '.1f'):>7} {f(t['max_pitch_deg'], '.1f'):>6} {f(t['max_roll_deg'], '.1f'):>6} "
                     f"{t['wall_s'] or 0:>7.1f}{' *' if t['number'] in front else '  '}{t['agent']}")
    lines.append("* on the Pareto front (success up, measured slip down): " + (", ".join(map(str, res["pareto"])) or "—"))
    for e in res["summary"]:
        p = ", ".join(f"{k}={fmt_value(v)}" for k, v in e["params"].items())

        def ms(k: str, fmt: str) -> str:
            m = e[k]
            return f(m["mean"], fmt) + ("" if m["sd"] is None else f" ± {format(m['sd'], fmt)}")

        lines.append(f"{p} over {e['n']} seed(s): success {ms('success_rate', '.2f')}, slip "
                     f"{ms('slip_rate_measured', '.4f')}, max pitch {ms('max_pitch_deg', '.1f')}°")
    lines.append(f"view: optuna-dashboard {res['storage']}")
    if res.get("plots"):
        lines.append("plots: " + ", ".join(res["plots"]))
    return "\n".join(lines)


# ---------------------------------------------------------------------- plots
def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "._-" else "_" for c in name)


def plot_sweep(res: dict[str, Any], folder: str | Path) -> list[Path]:
    """``tradeoff.png`` (success vs measured slip, a point per trial coloured by the first
    swept value, the Pareto front drawn) and ``metrics_vs_<param>.png`` per swept parameter
    (each figure against it, mean ± sd over seeds, a line per value of the other parameters)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    trials = res["trials"]
    names = list(trials[0]["params"]) if trials else []
    paths = [_plot_tradeoff(plt, res, names, folder)]
    for name in names:
        paths.append(_plot_metrics_vs(plt, res, name, names, folder))
    return paths


def _plot_tradeoff(plt: Any, res: dict[str, Any], names: list[str], folder: Path) -> Path:
    """``tradeoff.png``: success vs measured slip, a point per trial, the Pareto front drawn."""
    trials = res["trials"]
    fig, ax = plt.subplots(figsize=(6.4, 4.8))
    if trials:
        first = names[0] if names else None
        vals = [t["params"].get(first) for t in trials] if first else [0] * len(trials)
        xs = [t["slip_rate_measured"] for t in trials]
        ys = [t["success_rate"] for t in trials]
        _scatter_by_value(plt, fig, ax, first, vals, xs, ys)
        for t, x, y in zip(trials, xs, ys):
            ax.annotate(str(t["number"]), (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
        front = sorted((t for t in trials if t["number"] in set(res["pareto"])),
                       key=lambda t: (t["slip_rate_measured"], t["success_rate"]))
        if front:
            fx, fy = [t["slip_rate_measured"] for t in front], [t["success_rate"] for t in front]
            ax.plot(fx, fy, "r--", drawstyle="steps-post", lw=1.2, zorder=2)
            ax.scatter(fx, fy, s=150, facecolors="none", edgecolors="r", lw=1.5, zorder=4, label="Pareto front")
            ax.legend(fontsize=8)
    ax.set_xlabel("slip rate, measured (mean per step)")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.05, 1.05)
    ax.set_title(f"{res['study']}: safety vs success ({len(trials)} trials)", fontsize=9)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    p = folder / "tradeoff.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def _scatter_by_value(plt: Any, fig: Any, ax: Any, first: str | None, vals: list[Any], xs: list[Any],
                      ys: list[Any]) -> None:
    """The trials' points, coloured by the first swept value (a colour bar, or a legend for categories)."""
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals)
    if numeric:
        sc = ax.scatter(xs, ys, c=[float(v) for v in vals], cmap="viridis", s=46, edgecolors="k", zorder=3)
        fig.colorbar(sc, ax=ax, label=first)
    else:
        cats = sorted({str(v) for v in vals})
        cmap = plt.get_cmap("tab10")
        for i, c in enumerate(cats):
            sel = [j for j, v in enumerate(vals) if str(v) == c]
            ax.scatter([xs[j] for j in sel], [ys[j] for j in sel], color=cmap(i % 10), s=46, edgecolors="k",
                       zorder=3, label=f"{first}={c}")
        ax.legend(fontsize=8)


_LABELS = {"success_rate": "success rate", "slip_rate_measured": "slip rate (measured)",
           "slip_angle_measured_deg": "slip angle [deg]", "path_length_m": "path length [m] (successes)",
           "max_pitch_deg": "max pitch [deg]", "max_roll_deg": "max roll [deg]"}


def _plot_metrics_vs(plt: Any, res: dict[str, Any], name: str, names: list[str], folder: Path) -> Path:
    """``metrics_vs_<name>.png``: each figure against one swept parameter, mean ± sd over
    seeds, a line per value of the other parameters."""
    others = [n for n in names if n != name]
    groups: dict[str, list[dict[str, Any]]] = {}
    for e in res["summary"]:
        groups.setdefault(", ".join(f"{o}={fmt_value(e['params'][o])}" for o in others), []).append(e)
    xs_all = sorted({_sortable(e["params"][name]) for e in res["summary"]})
    categorical = any(kind == 1 for kind, _ in xs_all)
    pos = {v: i for i, (_, v) in enumerate(xs_all)}
    fig, axes = plt.subplots(2, 3, figsize=(12, 6.4))
    for ax, key in zip(axes.flat, METRICS):
        for label, es in groups.items():
            es = sorted(es, key=lambda e: _sortable(e["params"][name]))
            pts = [(e["params"][name], e[key]["mean"], e[key]["sd"] or 0.0) for e in es if e[key]["mean"] is not None]
            if not pts:
                continue
            x = [pos[_sortable(v)[1]] if categorical else float(v) for v, _, _ in pts]
            ax.errorbar(x, [m for _, m, _ in pts], yerr=[s for _, _, s in pts], marker="o", capsize=3,
                        label=label or None)
        if categorical:
            ax.set_xticks(range(len(xs_all)), [str(v) for _, v in xs_all])
        ax.set_xlabel(name)
        ax.set_ylabel(_LABELS[key])
        ax.grid(alpha=0.3)
    if others:
        axes.flat[0].legend(fontsize=7)
    fig.suptitle(f"{res['study']}: mean ± sd over seeds", fontsize=10)
    fig.tight_layout()
    p = folder / f"metrics_vs_{_safe(name)}.png"
    fig.savefig(p, dpi=100)
    plt.close(fig)
    return p
