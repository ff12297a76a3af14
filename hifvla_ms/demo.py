"""`make demo`: the main job on an embedded default, small enough for a few minutes on 2 cores.

Today it runs the smoke path (2 CPU envs of PushCube-v1, 20 random steps, one PNG per env).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hifvla_ms.envs.smoke import run_smoke


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("outputs/demo"))
    args = parser.parse_args(argv)
    r = run_smoke("PushCube-v1", num_envs=2, steps=20, out=args.out / "smoke", backend="auto", image_size=128)
    print(
        f"[demo] smoke: backend {r['backend']}, {r['env_steps_per_s']} env-steps/s, {r['frames_per_s']} frames/s"
    )
    for p in r["frames"]:
        print(f"[demo] frame: {p}")
    print(f"[demo] outputs in {args.out}/")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
