"""Our policy server under load: openpi clients (one observation per request, history kept on the
server) against our batched protocol carrying the same number of envs, side by side in one run.

    HEAVY_WHOLE=1 /work/tools/heavy .venv/bin/python benchmarks/openpi_server.py [--seconds 8]
        [--clients 1,4,16] [--image-size 128] [--history 8] [--out benchmarks/results/openpi_server.txt]

The server is `python -m hifvla_ms.serve` in its own process (one torch thread), serving a hif
checkpoint of the compact CPU size (random weights; speed does not depend on them), motion history h,
chunk 8. For each load C: C concurrent openpi `WebsocketClientPolicy` clients (real openpi-client,
run in the tool venv of scripts/openpi_venv.py), then one batched client sending C envs per request.
Rows report requests/s, observations answered per second (an openpi request is one observation,
a batched one is C) and per-request latency p50/p95 in ms; the ratio column is batched over openpi
observations/s. The openpi rows include the server's streaming codec motion per request; the
batched rows do not (our evaluator computes motion on its side and sends it).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
from openpi_venv import openpi_python  # noqa: E402


def make_checkpoint(folder: Path, image_size: int, history: int) -> Path:
    from hifvla_ms.policies.checkpoint import save_checkpoint
    from hifvla_ms.policies.models import HifConfig, HifPolicyModel, NormStats, build_vocab
    from hifvla_ms.training.synthetic import INSTRUCTIONS

    torch.manual_seed(0)
    vocab = build_vocab(list(INSTRUCTIONS))
    cfg = HifConfig(
        history=history, chunk=8, image_size=image_size, motion_grid=image_size // 16,
        vocab_size=len(vocab),
    )  # fmt: skip
    return save_checkpoint(folder / "ckpt", HifPolicyModel(cfg, NormStats(vocab=vocab)))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=8.0, help="measured time per row")
    p.add_argument("--clients", default="1,4,16")
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--history", type=int, default=8)
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "openpi_server.txt")
    a = p.parse_args()
    tool_python = openpi_python()
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = make_checkpoint(Path(tmp), a.image_size, a.history)
        port = free_port()
        env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
        server = subprocess.Popen(
            [sys.executable, "-m", "hifvla_ms.serve", "--policy", str(ckpt), "--port", str(port)],
            stdout=subprocess.PIPE, text=True, env=env, cwd=ROOT,
        )  # fmt: skip
        try:
            assert "serving" in server.stdout.readline(), "the server did not start"
            rows = []
            for c in [int(x) for x in a.clients.split(",")]:
                for mode in ("openpi", "batched"):
                    out = subprocess.run(
                        [str(tool_python), str(ROOT / "benchmarks" / "openpi_load_client.py"), "--port",
                         str(port), "--mode", mode, "--clients", str(c), "--seconds", str(a.seconds)],
                        capture_output=True, text=True, check=True, timeout=a.seconds * 10 + 120,
                    )  # fmt: skip
                    r = json.loads(out.stdout.strip().splitlines()[-1])
                    lat = np.array(r["latencies_ms"])
                    rows.append(
                        dict(
                            mode=mode, clients=c, req_s=r["requests"] / r["wall_s"],
                            obs_s=r["observations"] / r["wall_s"], p50=float(np.percentile(lat, 50)),
                            p95=float(np.percentile(lat, 95)), n=len(lat),
                        )
                    )  # fmt: skip
                    print(f"{mode:>8} C={c:<3} {rows[-1]['obs_s']:8.1f} obs/s", file=sys.stderr, flush=True)
        finally:
            server.terminate()
            server.wait(timeout=30)
    lines = [
        f"# benchmarks/openpi_server.py --seconds {a.seconds:g} --clients {a.clients} "
        f"--image-size {a.image_size} --history {a.history}",
        "# hif compact, chunk 8; server: one process, one torch thread; CPU",
        f"{'load C':>6} {'protocol':>9} {'req/s':>8} {'obs/s':>8} {'p50 ms':>8} {'p95 ms':>8} {'requests':>9} "
        f"{'batched/openpi obs/s':>21}",
    ]
    for i in range(0, len(rows), 2):
        o, b = rows[i], rows[i + 1]
        for r in (o, b):
            ratio = f"{b['obs_s'] / o['obs_s']:.2f}x" if r is b else ""
            lines.append(
                f"{r['clients']:>6} {r['mode']:>9} {r['req_s']:8.1f} {r['obs_s']:8.1f} {r['p50']:8.1f} "
                f"{r['p95']:8.1f} {r['n']:>9} {ratio:>21}"
            )
    text = "\n".join(lines) + "\n"
    print(text)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(text)


if __name__ == "__main__":
    main()
