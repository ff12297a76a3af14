"""The proprioceptive state contract: which env observation keys make a policy's ``state`` vector.

One spelling for everyone: the training loader reads them from datasets (``obs/<group>/<name>``),
the checkpoint policy from live env TensorDicts (``(<group>, <name>)``), and the policy configs
size their input from ``STATE_DIM``. Order matters: the vector is their concatenation.
"""

from __future__ import annotations

STATE_KEYS: tuple[tuple[str, str], ...] = (("agent", "qpos"), ("agent", "qvel"), ("extra", "tcp_pose"))
# Panda: 7 arm + 2 finger joints (qpos and qvel), and the TCP pose as position + wxyz quaternion.
STATE_WIDTHS: tuple[int, ...] = (9, 9, 7)
STATE_DIM = sum(STATE_WIDTHS)  # 25


def dataset_path(key: tuple[str, str]) -> str:
    """Where an env observation key is stored in a trajectory group: ``("agent", "qpos")`` -> ``obs/agent/qpos``."""
    return "obs/" + "/".join(key)


__all__ = ["STATE_DIM", "STATE_KEYS", "STATE_WIDTHS", "dataset_path"]
