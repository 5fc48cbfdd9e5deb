"""A training run's checkpoints: written whole into a temporary folder and renamed into
place (``checkpoint/``, the one before it in ``checkpoint.prev/``), checked, and the newest
intact one found for ``--resume``; ``progress.json`` mirrors the newest state."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path
from typing import Optional

from .store import atomic_save_model, atomic_write_text
from .train_spec import TrainError, TrainState
from .vec_env import vec_normalize


def save_reward_stats(vec, path: Path) -> None:
    """VecNormalize's running return statistics, written atomically (for --resume)."""
    norm = vec_normalize(vec)
    if norm is None:
        return
    import pickle

    from .store import atomic_write_bytes

    atomic_write_bytes(path, pickle.dumps({"ret_rms": norm.ret_rms, "returns": norm.returns}))


def load_reward_stats(vec, path: Path) -> None:
    norm = vec_normalize(vec)
    if norm is None or not path.is_file():
        return
    import pickle

    d = pickle.loads(path.read_bytes())
    norm.ret_rms = d["ret_rms"]
    if len(d["returns"]) == norm.num_envs:
        norm.returns = d["returns"]


def write_state(out: Path, state: TrainState, extra_wall: float = 0.0) -> None:
    d = dataclasses.asdict(state)
    d["wall_s"] = state.wall_s + extra_wall
    atomic_write_text(out / "progress.json", json.dumps(d, indent=2) + "\n")


CHECKPOINT, PREVIOUS = "checkpoint", "checkpoint.prev"


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_checkpoint(model, vec, out: Path, state: TrainState, extra_wall: float = 0.0) -> None:
    """Write a whole checkpoint and rotate: ``checkpoint/`` becomes ``checkpoint.prev/``.

    The files go into a temporary folder first (each written atomically and synced),
    which is then renamed into place: at every instant, a kill -9 leaves the newest
    complete checkpoint in ``checkpoint/`` or, between the two renames, in
    ``checkpoint.prev/``. ``progress.json`` is then updated for readers.
    """
    out = Path(out)
    tmp = out / f".checkpoint-{os.getpid()}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    atomic_save_model(model, tmp / "model.zip")
    save_reward_stats(vec, tmp / "reward_stats.pkl")
    d = dataclasses.asdict(state)
    d["wall_s"] = state.wall_s + extra_wall
    atomic_write_text(tmp / "state.json", json.dumps(d, indent=2) + "\n")
    _fsync_dir(tmp)
    cur, prev = out / CHECKPOINT, out / PREVIOUS
    # A stop that lands on a periodic checkpoint's step saves the same point again: that
    # one is replaced, and checkpoint.prev stays the earlier point to fall back to.
    same_step = cur.exists() and _timesteps_of(cur) == state.timesteps
    aside = out / f".checkpoint-{os.getpid()}.old" if same_step else prev
    if cur.exists():
        if aside.exists():
            shutil.rmtree(aside)
        os.replace(cur, aside)
    os.replace(tmp, cur)
    if same_step:
        shutil.rmtree(aside)
    _fsync_dir(out)
    write_state(out, state, extra_wall=extra_wall)


def _timesteps_of(ck: Path) -> Optional[int]:
    """The timesteps a checkpoint folder's ``state.json`` records (None if unreadable)."""
    try:
        return int(json.loads((ck / "state.json").read_text())["timesteps"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _checkpoint_problem(ck: Path, legacy_state: Optional[Path] = None) -> tuple[Optional[str], Optional[TrainState]]:
    """(None, state) for an intact checkpoint folder, else (what is wrong, None)."""
    import pickle
    import zipfile

    model = ck / "model.zip"
    if not model.is_file():
        return f"{ck.name}/model.zip is missing", None
    try:
        with zipfile.ZipFile(model) as z:
            bad = z.testzip()  # reads every member and checks its CRC
            if bad is not None:
                return f"{ck.name}/model.zip is corrupt ({bad} fails its checksum)", None
            if "data" not in z.namelist():
                return f"{ck.name}/model.zip is not an SB3 model (no 'data' member)", None
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as exc:
        return f"{ck.name}/model.zip is truncated or corrupt ({type(exc).__name__}: {exc})", None
    stats = ck / "reward_stats.pkl"
    if stats.is_file():
        try:
            pickle.loads(stats.read_bytes())
        except Exception as exc:  # noqa: BLE001 - any unpickling failure means corrupt
            return f"{ck.name}/reward_stats.pkl is corrupt ({type(exc).__name__})", None
    st = ck / "state.json"
    if not st.is_file():
        st = legacy_state  # a run folder from before rotation: progress.json goes with checkpoint/
    if st is None or not st.is_file():
        return f"{ck.name}/state.json is missing", None
    try:
        return None, TrainState(**json.loads(st.read_text()))
    except (OSError, ValueError, TypeError) as exc:
        return f"{st.relative_to(ck.parent)} is unreadable ({type(exc).__name__}: {exc})", None


def find_checkpoint(out: Path) -> tuple[Path, TrainState, list[str]]:
    """The newest intact checkpoint of a run: (folder, its state, problems with newer ones).

    Raises:
        TrainError: none is intact (one paragraph naming what is wrong with each).
    """
    out = Path(out)
    problems: list[str] = []
    for name in (CHECKPOINT, PREVIOUS):
        why, state = _checkpoint_problem(out / name, out / "progress.json" if name == CHECKPOINT else None)
        if why is None and state is not None:
            return out / name, state, problems
        problems.append(why or f"{name} is unusable")
    raise TrainError(
        f"{out} holds no intact checkpoint to resume: {'; '.join(problems)}. The run cannot continue; "
        f"start it again in a new folder (its command is in {out / 'config.yaml'})"
    )


def trim_episodes(out: Path, timesteps: int) -> None:
    """Drop episodes.csv rows logged after the checkpoint a run resumes from."""
    path = out / "episodes.csv"
    if not path.is_file():
        return
    lines = path.read_text().splitlines(keepends=True)
    keep = lines[:1]
    for line in lines[1:]:
        head = line.split(",", 1)[0]
        if head.isdigit() and int(head) <= timesteps:
            keep.append(line)
    if len(keep) != len(lines):
        atomic_write_text(path, "".join(keep))
