"""Inspect, validate and repair datasets (`python -m hifvla_ms.data inspect|validate|repair PATH`)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import h5py
import numpy as np

from hifvla_ms.data.writer import COMMIT_FILE, FORMAT_NAME, QUARANTINE_DIR, SHARD_DIR, DatasetWriter


class DatasetError(ValueError):
    """A dataset file is missing, corrupt, truncated, foreign or inconsistent."""


def dataset_files(path: Path) -> list[Path]:
    """The `.h5` files a path names: the file itself, or every `<task>.h5` in a collection folder."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path} does not exist")
    if path.is_dir():
        files = sorted(p for p in path.glob("*.h5"))
        pending = sorted((path / SHARD_DIR).glob("*/seed_*.h5"))
        if not files and pending:
            raise DatasetError(
                f"{path} holds no consolidated dataset yet, but {len(pending)} finished episode(s) wait in "
                f"{path / SHARD_DIR} (the collector was stopped early): run `python -m hifvla_ms.data repair {path}` "
                "or collect again with --resume"
            )
        if not files:
            raise DatasetError(
                f"{path} holds no .h5 dataset files (expected <task>.h5 from hifvla_ms.collect)"
            )
        return files
    if path.suffix != ".h5":
        raise DatasetError(f"{path} is not an .h5 dataset file")
    return [path]


def open_h5(path: Path) -> h5py.File:
    """Open an HDF5 file for reading, turning h5py's low-level errors into a `DatasetError`."""
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise DatasetError(
            f"{path} is not a readable HDF5 file (truncated or corrupt: {exc}). If hifvla_ms.collect wrote it, "
            f"run `python -m hifvla_ms.data repair {path.parent}` to rebuild it from its episode shards, or "
            "re-collect with --resume."
        ) from exc


def load_json(h5_path: Path) -> dict:
    json_path = h5_path.with_suffix(".json")
    if not json_path.exists():
        raise DatasetError(
            f"{json_path} is missing: every <task>.h5 needs the <task>.json written beside it (if "
            f"hifvla_ms.collect wrote it, `python -m hifvla_ms.data repair {h5_path.parent}` restores it)"
        )
    try:
        doc = json.loads(json_path.read_text())
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{json_path} is not valid JSON ({exc})") from exc
    for key in ("env_info", "episodes"):
        if key not in doc:
            raise DatasetError(f"{json_path} has no {key!r}: not a ManiSkill trajectory JSON")
    return doc


def _check_traj(name: str, g: h5py.Group, ep: dict, problems: list[str]) -> None:
    def need(key: str) -> h5py.Dataset | None:
        if key not in g:
            problems.append(f"{name}: missing {key}")
            return None
        return g[key]

    actions = need("actions")
    if actions is None:
        return
    t = actions.shape[0]
    if actions.dtype != np.float32 or actions.ndim != 2:
        problems.append(f"{name}: actions must be float32 [T, A], got {actions.dtype} {actions.shape}")
    if ep.get("elapsed_steps") != t:
        problems.append(f"{name}: JSON elapsed_steps {ep.get('elapsed_steps')} != {t} actions")
    for key in ("rewards", "terminated", "truncated", "success", "fail"):
        ds = need(key)
        if ds is not None and ds.shape[0] != t:
            problems.append(f"{name}: {key} has {ds.shape[0]} rows, expected {t}")
    if "subgoals" in g and g["subgoals"].shape[0] != t:
        problems.append(f"{name}: subgoals has {g['subgoals'].shape[0]} rows, expected {t}")
    if bool(ep.get("success")) != bool(np.asarray(g["success"]).any()):
        problems.append(f"{name}: JSON success {ep.get('success')} disagrees with the success array")

    def check_obs(key: str, ds: h5py.Dataset) -> None:
        if ds.shape[0] != t + 1:
            problems.append(f"{name}: {key} has {ds.shape[0]} rows, expected T+1 = {t + 1}")
        if key.endswith("/rgb") and (ds.dtype != np.uint8 or ds.ndim != 4 or ds.shape[-1] != 3):
            problems.append(f"{name}: {key} must be uint8 [T+1, H, W, 3], got {ds.dtype} {ds.shape}")
        if key.startswith("env_states/") and ds.ndim != 2:
            problems.append(
                f"{name}: {key} is {ds.shape}; ManiSkill's replay CLI needs every state leaf [T+1, D] "
                "(a per-env scalar [T+1, 1]): collect again with this version"
            )
        if key.startswith("obs/motion/"):
            cam = key.split("/")[-1]
            rgb_key = f"obs/sensor_data/{cam}/rgb"
            if rgb_key in g:
                h, w = g[rgb_key].shape[1:3]
                want = (t + 1, 2, -(-h // 16), -(-w // 16))
                if ds.shape != want or ds.dtype != np.float32:
                    problems.append(f"{name}: {key} must be float32 {want}, got {ds.dtype} {ds.shape}")
            for attr in ("codec", "normalization"):
                if attr not in ds.attrs:
                    problems.append(f"{name}: {key} lacks the {attr!r} attribute")

    for root in ("obs", "env_states"):
        if root not in g:
            if root == "obs":
                problems.append(f"{name}: missing obs")
            continue
        if isinstance(g[root], h5py.Dataset):
            check_obs(root, g[root])
            continue
        g[root].visititems(
            lambda k, ds, r=root: check_obs(f"{r}/{k}", ds) if isinstance(ds, h5py.Dataset) else None
        )


def validate_file(h5_path: Path) -> tuple[list[str], list[str]]:
    """Return (problems, warnings) for one `<task>.h5`; raise `DatasetError` if it cannot be read at all."""
    doc = load_json(h5_path)
    problems: list[str] = []
    warnings: list[str] = []
    with open_h5(h5_path) as f:
        trajs = sorted((k for k in f if k.startswith("traj_")), key=lambda k: int(k.split("_")[1]))
        if not trajs and doc["episodes"]:
            raise DatasetError(f"{h5_path} has no traj_<n> groups: not a ManiSkill trajectory file")
        if f.attrs.get("format") != FORMAT_NAME:
            warnings.append(f"{h5_path.name}: no hifvla-ms format attribute (written by another tool?)")
        if len(trajs) != len(doc["episodes"]):
            problems.append(
                f"{h5_path.name}: {len(trajs)} traj groups but {len(doc['episodes'])} JSON episodes"
            )
        seeds = [e.get("episode_seed") for e in doc["episodes"]]
        dupes = sorted({s for s in seeds if seeds.count(s) > 1})
        if dupes:
            problems.append(f"{h5_path.name}: duplicate episode seeds {dupes}")
        for ep in doc["episodes"]:
            name = f"traj_{ep['episode_id']}"
            if name not in f:
                problems.append(f"{h5_path.name}: JSON episode {ep['episode_id']} has no {name} group")
                continue
            g = f[name]
            if int(g.attrs.get("episode_seed", ep["episode_seed"])) != ep["episode_seed"]:
                problems.append(f"{name}: seed attribute disagrees with the JSON")
            _check_traj(f"{h5_path.name}/{name}", g, ep, problems)
    shard_dir = h5_path.parent / SHARD_DIR / h5_path.stem
    pending = sorted(shard_dir.glob("seed_*.h5")) if shard_dir.exists() else []
    if pending:
        warnings.append(
            f"{h5_path.name}: {len(pending)} finished episode(s) not yet consolidated in {shard_dir}; "
            f"run `python -m hifvla_ms.data repair {h5_path.parent}` or collect with --resume"
        )
    if (shard_dir / COMMIT_FILE).exists():
        problems.append(
            f"{h5_path.name}: a consolidation was interrupted between its renames; run "
            f"`python -m hifvla_ms.data repair {h5_path.parent}` to finish it"
        )
    if (shard_dir / QUARANTINE_DIR).exists():
        warnings.append(
            f"{h5_path.name}: unreadable shard(s) were moved to {shard_dir / QUARANTINE_DIR} "
            "(see reasons.jsonl there); nothing was deleted"
        )
    return problems, warnings


def validate_dataset(path: Path) -> tuple[list[str], list[str]]:
    """Validate a file or collection folder: (problems, warnings). Unreadable files raise `DatasetError`."""
    problems, warnings = [], []
    for h5_path in dataset_files(Path(path)):
        p, w = validate_file(h5_path)
        problems += p
        warnings += w
    return problems, warnings


def inspect_dataset(path: Path) -> str:
    """A human-readable summary of a file or collection folder."""
    lines = []
    for h5_path in dataset_files(Path(path)):
        doc = load_json(h5_path)
        eps = doc["episodes"]
        with open_h5(h5_path) as f:
            lines.append(f"{h5_path}  ({doc['env_info'].get('env_id')}, {len(eps)} episodes)")
            lines.append(f"  env_kwargs: {json.dumps(doc['env_info'].get('env_kwargs', {}))}")
            if eps:
                lengths = [e["elapsed_steps"] for e in eps]
                succ = np.mean([bool(e.get("success")) for e in eps])
                lines.append(
                    f"  success {succ:.0%}, length mean {np.mean(lengths):.1f} "
                    f"[{min(lengths)}, {max(lengths)}], seeds {[e['episode_seed'] for e in eps][:8]}..."
                )
                lines.append(f"  instruction[0]: {eps[0].get('instruction', '')!r}")
                g = f[f"traj_{eps[0]['episode_id']}"]
                lines.append("  traj_0:")

                def show(name: str, obj, g=g) -> None:
                    if isinstance(obj, h5py.Dataset):
                        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in obj.attrs.items()}
                        extra = f"  {attrs}" if attrs else ""
                        lines.append(f"    {name}: {obj.dtype} {obj.shape}{extra}")

                g.visititems(show)
    return "\n".join(lines)


def repair_dataset(path: Path) -> list[str]:
    """Rebuild every `<task>.h5` in a collection folder from its consolidated file and shards.

    A consolidated file that is unreadable is moved aside (`.corrupt-<time>`), and the episodes
    still in shards are kept; the report says how many were lost.
    """
    path = Path(path)
    root = path if path.is_dir() else path.parent
    shard_root = root / SHARD_DIR
    tasks = {p.stem for p in root.glob("*.h5")} | (
        {p.name for p in shard_root.iterdir()} if shard_root.exists() else set()
    )
    report = []
    for task in sorted(tasks):
        h5_path, json_path = root / f"{task}.h5", root / f"{task}.json"
        if DatasetWriter(root, task, {}, name=task).recover():
            report.append(f"{task}: finished a consolidation that was interrupted between its renames")
        lost = 0
        if h5_path.exists():
            try:
                load_json(h5_path)
                open_h5(h5_path).close()
            except DatasetError as exc:
                stamp = time.strftime("%Y%m%d-%H%M%S")
                lost = len(json.loads(json_path.read_text())["episodes"]) if _json_ok(json_path) else -1
                h5_path.rename(h5_path.with_name(f"{h5_path.name}.corrupt-{stamp}"))
                if json_path.exists():
                    json_path.rename(json_path.with_name(f"{json_path.name}.corrupt-{stamp}"))
                report.append(f"{task}: moved unreadable {h5_path.name} aside ({exc.__class__.__name__})")
        env_info = {"env_id": task}
        for candidate in (json_path, *sorted(root.glob(f"{task}.json.corrupt-*"))):
            if _json_ok(candidate):
                env_info = json.loads(candidate.read_text())["env_info"]
                break
        writer = DatasetWriter(root, task, env_info, name=task)
        n = writer.consolidate()
        msg = f"{task}: {n} episodes in {h5_path.name}"
        if writer.quarantined():
            msg += (
                f"; {len(writer.quarantined())} unreadable shard(s) kept in "
                f"{writer.shard_dir / QUARANTINE_DIR} (reasons.jsonl says why)"
            )
        if lost:
            msg += (
                f" ({'an unknown number of' if lost < 0 else lost} episode(s) in the corrupt file were lost)"
            )
        report.append(msg)
    return report


def _json_ok(path: Path) -> bool:
    try:
        return "episodes" in json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return False
