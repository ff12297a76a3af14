"""Crash-safe writing of a ManiSkill-compatible dataset: `DIR/<task>.h5` + `DIR/<task>.json`.

Durability model:
1. Each finished episode is first written to its own shard, `DIR/.shards/<task>/seed_<seed>.h5`:
   written to a temporary name, fsynced, then renamed. A rename is atomic, so a shard either
   exists complete or not at all: once `write_episode` returns, the episode survives `kill -9`.
   Every finished attempt (kept or not, with why it was dropped) is also appended to
   `attempts.jsonl` (fsynced), which is how `--resume` avoids re-using a seed; an episode dropped
   only because the requested count was already reached leaves its seed collectable.
2. `consolidate()` builds `<task>.h5` / `<task>.json` from the previous consolidated file plus the
   new shards into temporary files, then commits them as one step: it writes (fsynced) a journal
   `.shards/<task>/consolidate.commit` naming both temporary files, renames the two into place,
   removes the journal, and only then deletes the shards it absorbed. A crash before the journal
   leaves the old pair; a crash after it (even between the two renames) is rolled forward by the
   next `consolidate()` (run by `--resume` or `python -m hifvla_ms.data repair DIR`), which
   finishes the renames before reading anything. Either way the shards are still there and are
   absorbed, skipping seeds already present.
3. Nothing is ever deleted because of an error: a shard that cannot be read (a lock conflict,
   EMFILE, NFS, a damaged file) is moved to `.shards/<task>/quarantine/` with the reason appended
   to `quarantine/reasons.jsonl`, and `consolidate()` reports it. Only shards whose episodes are
   durably in the consolidated file are removed.

HDF5 itself is not crash-safe under concurrent writes, which is why the big file is never
appended to in place.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import h5py
import numpy as np

from hifvla_ms.data.episode import EpisodeRecord
from hifvla_ms.durable import durable_replace, fsync_path
from hifvla_ms.envs.registry import replayable_env_id

FORMAT_NAME = "hifvla-ms"
FORMAT_VERSION = 1
SHARD_DIR = ".shards"
QUARANTINE_DIR = "quarantine"
COMMIT_FILE = "consolidate.commit"

# Tests set this to a function of a point name ("before_commit", "between_renames") that raises
# to simulate a crash there; it is None in normal use.
FAULT_HOOK = None


def _fault_point(name: str) -> None:
    if FAULT_HOOK is not None:
        FAULT_HOOK(name)


RGB_COMPRESSION = dict(compression="gzip", compression_opts=4)


def write_traj_group(group: h5py.Group, ep: EpisodeRecord) -> None:
    """Write one episode into `group` (a `traj_<n>`) in RecordEpisode's layout plus our additions."""
    for key, arr in ep.obs.items():
        path = "obs" if key == "" else f"obs/{key}"
        if arr.dtype == np.uint8 and arr.ndim == 4:  # images: one chunk per frame, compressed
            group.create_dataset(path, data=arr, chunks=(1, *arr.shape[1:]), **RGB_COMPRESSION)
        else:
            group.create_dataset(path, data=arr)
    for key, arr in ep.env_states.items():
        group.create_dataset(f"env_states/{key}", data=arr)
    group.create_dataset("actions", data=ep.actions.astype(np.float32))
    group.create_dataset("rewards", data=ep.rewards.astype(np.float32))
    for name in ("terminated", "truncated", "success", "fail"):
        group.create_dataset(name, data=getattr(ep, name).astype(bool))
    if ep.subgoals is not None:
        group.create_dataset("subgoals", data=ep.subgoals.astype(bool))
        group.create_dataset("subgoal_steps", data=np.asarray(ep.subgoal_steps(), dtype=np.int64))
    for cam, mv in ep.motion.items():
        ds = group.create_dataset(f"obs/motion/{cam}", data=mv.astype(np.float32), compression="gzip")
        for k, v in ep.motion_attrs.items():
            ds.attrs[k] = v
    group.attrs["instruction"] = ep.instruction
    group.attrs["episode_seed"] = ep.seed
    group.attrs["fail_reason"] = ep.fail_reason


def episode_json(ep: EpisodeRecord, episode_id: int) -> dict:
    """The `episodes[i]` entry of RecordEpisode's JSON, with our additions."""
    return dict(
        episode_id=episode_id,
        episode_seed=ep.seed,
        reset_kwargs=dict(seed=ep.seed, options={}),
        control_mode=ep.control_mode,
        elapsed_steps=ep.length,
        success=ep.succeeded,
        fail=bool(ep.fail.any()),
        instruction=ep.instruction,
        subgoal_steps=ep.subgoal_steps(),
        fail_reason=ep.fail_reason,
    )


class DatasetWriter:
    """Writes episodes of one task durably and consolidates them into `<task>.h5` / `<task>.json`."""

    def __init__(
        self, out_dir: Path, task_id: str, env_info: dict, meta: dict | None = None, name: str | None = None
    ):
        """`name` is the file stem (default the task id; `Task-v1_variant` for suite variants)."""
        self.out_dir = Path(out_dir)
        self.task_id = task_id
        self.name = name or task_id
        # `module:TaskId`, so ManiSkill's replay CLI finds our task in a fresh process (see replayable_env_id)
        # (`repair` builds a writer with no env_info only to finish an interrupted consolidation.)
        self.env_info = {**env_info, "env_id": replayable_env_id(env_info.get("env_id", task_id))}
        self.meta = meta or {}
        self.shard_dir = self.out_dir / SHARD_DIR / self.name
        self.shard_dir.mkdir(parents=True, exist_ok=True)
        self.h5_path = self.out_dir / f"{self.name}.h5"
        self.json_path = self.out_dir / f"{self.name}.json"
        self.attempts_path = self.shard_dir / "attempts.jsonl"

    # -- durable per-episode writes -----------------------------------------------------------------
    def write_episode(self, ep: EpisodeRecord, attempt: int) -> Path:
        """Write `ep` as a shard; durable when this returns."""
        final = self.shard_dir / f"seed_{ep.seed:010d}.h5"
        tmp = final.with_suffix(".h5.tmp")
        with h5py.File(tmp, "w") as f:
            write_traj_group(f.create_group("traj_0"), ep)
            f.attrs["episode_json"] = json.dumps(episode_json(ep, 0))
            f.attrs["attempt"] = attempt
        durable_replace(tmp, final)
        return final

    def log_attempt(
        self, seed: int, attempt: int, success: bool, kept: bool, dropped: str | None = None
    ) -> None:
        """Append one finished attempt; `dropped` says why an episode was not kept ("failed": the
        keep rule refused it; "quota": it would have been kept but the requested count was reached,
        so its seed stays collectable by a later `--resume` with a larger count)."""
        row = dict(seed=seed, attempt=attempt, success=success, kept=kept, time=time.time())
        if not kept:
            row["dropped"] = dropped or "failed"
        line = json.dumps(row)
        with open(self.attempts_path, "a") as fh:
            fh.write(line + "\n")
            fh.flush()
            os.fsync(fh.fileno())

    def attempts(self) -> list[dict]:
        """Finished attempts logged so far (a torn last line from a crash is ignored)."""
        if not self.attempts_path.exists():
            return []
        rows = []
        for line in self.attempts_path.read_text().splitlines():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                continue
        return rows

    def used_seeds(self) -> set[int]:
        """Seeds a `--resume` must not reset again: kept episodes and attempts the keep rule refused
        (not those dropped at the quota, which a larger count may still collect)."""
        tried = {a["seed"] for a in self.attempts() if a.get("dropped") != "quota"}
        return tried | set(self.kept_seeds())

    # -- consolidation ------------------------------------------------------------------------------
    def consolidated_seeds(self) -> list[int]:
        self.recover()
        if not self.json_path.exists():
            return []
        return [e["episode_seed"] for e in json.loads(self.json_path.read_text())["episodes"]]

    def pending_shards(self) -> list[Path]:
        return sorted(self.shard_dir.glob("seed_*.h5"))

    def kept_seeds(self) -> list[int]:
        """Seeds of every kept episode: consolidated or still in a shard."""
        shards = [int(p.stem.split("_")[1]) for p in self.pending_shards()]
        return sorted(set(self.consolidated_seeds()) | set(shards))

    def quarantine(self, path: Path, reason: str) -> Path:
        """Move `path` aside to `.shards/<task>/quarantine/` and record why; never delete it."""
        qdir = self.shard_dir / QUARANTINE_DIR
        qdir.mkdir(exist_ok=True)
        dest = qdir / path.name
        n = 1
        while dest.exists():
            dest, n = qdir / f"{path.name}.{n}", n + 1
        os.replace(path, dest)
        line = json.dumps(dict(file=dest.name, original=str(path), reason=reason, time=time.time()))
        with open(qdir / "reasons.jsonl", "a") as fh:
            fh.write(line + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        fsync_path(qdir)
        return dest

    def quarantined(self) -> list[dict]:
        """The `reasons.jsonl` rows of shards moved aside so far."""
        log = self.shard_dir / QUARANTINE_DIR / "reasons.jsonl"
        return [json.loads(line) for line in log.read_text().splitlines() if line] if log.exists() else []

    def recover(self) -> bool:
        """Finish a consolidation that crashed after its commit journal was written; True if it did."""
        journal = self.shard_dir / COMMIT_FILE
        if not journal.exists():
            return False
        try:
            pairs = json.loads(journal.read_text())["renames"]
        except (json.JSONDecodeError, KeyError):
            journal.unlink()  # torn before its fsync: the commit never happened, the old pair is intact
            return False
        for tmp, final in pairs:
            if (self.out_dir / tmp).exists():
                durable_replace(self.out_dir / tmp, self.out_dir / final)
        journal.unlink()
        fsync_path(self.shard_dir)
        return True

    def consolidate(self) -> int:
        """Merge the consolidated file and pending shards into a new `<task>.h5`; return #episodes."""
        self.recover()
        shards = []
        for path in self.pending_shards():
            try:
                with h5py.File(path, "r") as f:
                    shards.append((int(f.attrs["attempt"]), path))
            except (OSError, KeyError) as exc:
                dest = self.quarantine(path, f"{exc.__class__.__name__}: {exc}")
                print(f"warning: could not read shard {path} ({exc}); moved it to {dest}", file=sys.stderr)
        shards.sort()
        tmp_h5 = self.h5_path.with_suffix(".h5.tmp")
        episodes: list[dict] = []
        with h5py.File(tmp_h5, "w") as out:
            if self.h5_path.exists():
                old_eps = json.loads(self.json_path.read_text())["episodes"]
                with h5py.File(self.h5_path, "r") as old:
                    for ep in old_eps:
                        n = len(episodes)
                        old.copy(old[f"traj_{ep['episode_id']}"], out, name=f"traj_{n}")
                        episodes.append({**ep, "episode_id": n})
            have = {e["episode_seed"] for e in episodes}
            for _, path in shards:
                with h5py.File(path, "r") as f:
                    ep = json.loads(f.attrs["episode_json"])
                    if ep["episode_seed"] in have:
                        continue
                    n = len(episodes)
                    f.copy(f["traj_0"], out, name=f"traj_{n}")
                    episodes.append({**ep, "episode_id": n})
                    have.add(ep["episode_seed"])
            out.attrs["format"] = FORMAT_NAME
            out.attrs["format_version"] = FORMAT_VERSION
        doc = dict(
            env_info=self.env_info,
            episodes=episodes,
            hifvla_ms={"format_version": FORMAT_VERSION, **self.meta},
        )
        tmp_json = self.json_path.with_suffix(".json.tmp")
        tmp_json.write_text(json.dumps(doc, indent=1))
        for tmp in (tmp_h5, tmp_json):
            fsync_path(tmp)
        _fault_point("before_commit")
        journal = self.shard_dir / COMMIT_FILE
        renames = [
            [str(t.relative_to(self.out_dir)), str(f.relative_to(self.out_dir))]
            for t, f in ((tmp_h5, self.h5_path), (tmp_json, self.json_path))
        ]
        with open(journal.with_suffix(".tmp"), "w") as fh:
            fh.write(json.dumps(dict(renames=renames)))
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(journal.with_suffix(".tmp"), journal)
        fsync_path(self.shard_dir)
        durable_replace(tmp_h5, self.h5_path)
        _fault_point("between_renames")
        durable_replace(tmp_json, self.json_path)
        journal.unlink()
        fsync_path(self.shard_dir)
        for _, path in shards:
            path.unlink(missing_ok=True)
        return len(episodes)
