"""The ``lunar-demo`` command line. Thin: each command calls one library function.

Exit status: 0 on success, 2 on bad input (one paragraph on stderr, no traceback),
1 on an internal error. ``--json`` prints one JSON object on stdout; progress and logs
go to stderr.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any, Optional

import typer

app = typer.Typer(
    name="lunar-demo",
    help="Learning-based lunar rover path planning lab (Yu et al., Sensors 2021): "
    "terrain, env, agents, and the browser viewer.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
terrain_app = typer.Typer(
    help="Make or read a lunar height map: preview PNG and statistics. "
    "Sub-command `fetch` downloads public DEM tiles.",
    invoke_without_command=True,
    no_args_is_help=False,
)
app.add_typer(terrain_app, name="terrain")


class UserError(Exception):
    """Bad input from the user: reported in one paragraph, exit status 2."""


def _user_errors() -> tuple[type[BaseException], ...]:
    from lunar_env.config import ConfigError
    from lunar_env.terrain import TerrainError

    return (UserError, ConfigError, TerrainError, FileNotFoundError)


def _emit(obj: Any, as_json: bool, human: str) -> None:
    if as_json:
        sys.stdout.write(json.dumps(obj, indent=2, default=_json_default) + "\n")
    else:
        sys.stdout.write(human.rstrip() + "\n")
    sys.stdout.flush()


def _json_default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _log(msg: str) -> None:
    sys.stderr.write(msg.rstrip() + "\n")
    sys.stderr.flush()


# ---------------------------------------------------------------------- terrain
def _format_stats(s: dict[str, Any]) -> str:
    lines = [
        f"provenance      {s['provenance']}",
        f"size            {s['size_m'][0]:g} × {s['size_m'][1]:g} m  ({s['shape'][1]} × {s['shape'][0]} cells of {s['cell_m']:g} m)",
        f"height          min {s['height_min_m']:.2f}  max {s['height_max_m']:.2f}  mean {s['height_mean_m']:.2f} m",
        f"slope           mean {s['slope_mean_deg']:.2f}  p50 {s['slope_p50_deg']:.2f}  p90 {s['slope_p90_deg']:.2f}  "
        f"p95 {s['slope_p95_deg']:.2f}  p99 {s['slope_p99_deg']:.2f}  max {s['slope_max_deg']:.2f} deg",
        f"craters, rocks  {s['craters']}, {s['rocks']}",
        f"no-data         {100 * s['nodata_fraction']:.3f} % filled",
        f"memory          {s['memory_mb']:.1f} MB",
    ]
    if "generation_s" in s:
        lines.append(f"generated in    {s['generation_s']:.2f} s")
    if "preview" in s:
        lines.append(f"preview         {s['preview']}")
    return "\n".join(lines)


@terrain_app.callback()
def terrain(
    ctx: typer.Context,
    stage: str = typer.Option("scene2", help="Curriculum stage whose terrain recipe to use (scene1-3, test1-5)."),
    seed: int = typer.Option(0, help="Procedural seed."),
    dem: Optional[Path] = typer.Option(None, help="Read this real DEM (GeoTIFF, PDS3 .IMG/.LBL, ISIS3 .cub, .npy+sidecar) instead."),
    small: bool = typer.Option(False, help="Use the stage's small variant."),
    out: Optional[Path] = typer.Option(None, help="Write a preview PNG here."),
    colour: str = typer.Option("slope", help="Preview colouring: slope or elevation."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
) -> None:
    """Make a stage's height map (or read --dem FILE), print its statistics, write a preview."""
    if ctx.invoked_subcommand is not None:
        return
    from curricula import load_stage
    from lunar_env.preview import render_preview
    from lunar_env.scene import build_heightmap

    t0 = time.perf_counter()
    if dem is not None:
        from lunar_env.dem import read_dem

        hm = read_dem(dem)
    else:
        cfg = load_stage(stage, small=small)
        hm = build_heightmap(cfg.terrain, seed)
    stats = hm.stats()
    stats["generation_s"] = time.perf_counter() - t0
    stats["source"] = str(dem) if dem is not None else stage
    if out is not None:
        stats["preview"] = str(render_preview(hm, out, colour=colour))
    _emit(stats, as_json, _format_stats(stats))


@terrain_app.command("fetch")
def terrain_fetch(
    url: str = typer.Argument(..., help="URL of a public DEM tile, or a known name (see --list)."),
    force: bool = typer.Option(False, help="Download again even if cached."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
) -> None:
    """Download a public DEM tile into the user data folder (cached), and print its path."""
    from lunar_env.dem import KNOWN_DEMS, fetch

    target = KNOWN_DEMS.get(url, url)
    path = fetch(target, force=force)
    _emit({"url": target, "path": str(path)}, as_json, str(path))


# ------------------------------------------------------------------------ bench
@app.command()
def bench(
    stages: str = typer.Option("scene1,scene2,scene3", help="Comma-separated stages."),
    modes: str = typer.Option("physics,kinematic", help="Comma-separated dynamics modes."),
    steps: int = typer.Option(1000, min=10, help="Timed control steps per case."),
    subproc: bool = typer.Option(True, help="Also measure SubprocVecEnv on all cores."),
    small: bool = typer.Option(False, help="Use the stages' small variants."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
) -> None:
    """Control steps per second per mode and stage, cost of each part, memory, reset times."""
    from curricula import stage_names
    from lunar_env.bench import format_table, run_bench

    st = [s.strip() for s in stages.split(",") if s.strip()]
    md = [m.strip() for m in modes.split(",") if m.strip()]
    bad = [s for s in st if s not in stage_names()]
    if bad:
        raise UserError(f"unknown stage(s) {', '.join(bad)}; valid stages are: {', '.join(stage_names())}")
    bad = [m for m in md if m not in ("physics", "kinematic")]
    if bad:
        raise UserError(f"unknown mode(s) {', '.join(bad)}; use physics and/or kinematic")
    report = run_bench(st, md, steps=steps, subproc=subproc, small=small, log=_log)
    _emit(report, as_json, format_table(report))


def main() -> None:
    """Entry point: maps user errors to exit 2 and internal errors to exit 1."""
    try:
        app(standalone_mode=False)
    except typer.Exit as exc:
        raise SystemExit(exc.exit_code)
    except typer.Abort:
        _log("aborted")
        raise SystemExit(130)
    except KeyboardInterrupt:
        _log("interrupted")
        raise SystemExit(130)
    except Exception as exc:  # noqa: BLE001 - the one place errors become exit codes
        # Typer's own usage errors (bad option, missing argument) know how to show themselves.
        if isinstance(exc, typer.TyperException) and hasattr(exc, "show"):
            exc.show()
            raise SystemExit(getattr(exc, "exit_code", 2))
        if isinstance(exc, _user_errors()):
            _log(f"error: {exc}")
            raise SystemExit(2)
        import traceback

        traceback.print_exc(file=sys.stderr)
        _log(f"internal error: {type(exc).__name__}: {exc}. Please report it with the command you ran.")
        raise SystemExit(1)


if __name__ == "__main__":
    main()
