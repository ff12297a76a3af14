"""Replay a collected dataset with ManiSkill's own tool (`mani_skill.trajectory.replay_trajectory`).

A thin convenience: the file needs nothing of ours to replay, because its JSON names the task as
`module:TaskId` (see `hifvla_ms.envs.registry.replayable_env_id`); this only fills in the
arguments for the common case (restore the recorded env states step by step, on the backend the
data was collected with) and passes any other ManiSkill flag through.
"""

from __future__ import annotations

from pathlib import Path

from hifvla_ms.data.validate import DatasetError, load_json


def replay_argv(path: Path, save_video: bool = False, extra: tuple[str, ...] = ()) -> list[str]:
    """The `replay_trajectory` arguments for `path`; `extra` (ManiSkill flags) is appended as given."""
    path = Path(path)
    if path.suffix != ".h5" or not path.is_file():
        raise DatasetError(f"{path} is not a <task>.h5 file: give one file of a collection folder")
    load_json(path)  # the JSON must sit beside it (a clear error here, not a KeyError inside ManiSkill)
    argv = ["--traj-path", str(path)]
    if not any(a in extra for a in ("--use-env-states", "--use-first-env-state")):
        argv.append("--use-env-states")
    if save_video:
        argv.append("--save-video")
    return argv + list(extra)


def replay(path: Path, save_video: bool = False, extra: tuple[str, ...] = ()) -> None:
    """Run ManiSkill's replay on `path` in this process (it prints `Replayed N episodes, ...`)."""
    from mani_skill.trajectory.replay_trajectory import main, parse_args

    main(parse_args(replay_argv(path, save_video, extra)))


__all__ = ["replay", "replay_argv"]
