"""One episode against a running ``fare serve``, with a synthetic robot.

The loop a robot stack runs: ask the server for its cameras, open a session, send the
initial frame, then per chunk execute the actions, capture the keyframes the response asks
for and send them with the actions that ran. Replace ``SyntheticRobot`` with your robot.

    pip install ./clients/python
    python clients/python/examples/episode.py --server 127.0.0.1:50051 --chunks 5
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np
from fare_client import FareClient


class SyntheticRobot:
    """Stands in for a robot: flat-colour views that brighten as the executed actions grow."""

    def __init__(self, cameras, seed: int = 0):
        self.sizes = [(c.height, c.width) for c in cameras]
        self.level = 40 + seed % 50
        self.t = 0.0

    def capture(self) -> list[np.ndarray]:
        """One keyframe: an HxWx3 uint8 view per camera, in the server's camera order."""
        return [np.full((h, w, 3), (self.level % 256, (self.level + 40 * i) % 256, 90), np.uint8)
                for i, (h, w) in enumerate(self.sizes)]

    def execute(self, actions: np.ndarray, keyframes: int):
        """Runs an action chunk [steps, channels], capturing ``keyframes`` keyframes evenly
        while it runs; returns them, their capture times and the actions that ran."""
        every = max(1, len(actions) // keyframes)
        captured, times = [], []
        for t, row in enumerate(actions):
            self.level += int(np.abs(row).sum() * 10) % 3 + 1
            self.t += 0.04
            if (t + 1) % every == 0 and len(captured) < keyframes:
                captured.append(self.capture())
                times.append(self.t)
        return captured, times, actions.copy()


def run_episode(client: FareClient, chunks: int, seed: int = 0, instruction: str = "lift the cup",
                fare: dict | None = None):
    """Runs ``chunks`` chunks; returns the StepResults."""
    robot = SyntheticRobot(client.server_info().cameras, seed)
    results = []
    with client.session(instruction, seed, fare=fare) as session:
        r = session.step([robot.capture()], None)  # the initial frame
        results.append(r)
        while len(results) < chunks:
            # Execute every step received (a pinned chunk comes without its pinned frame's
            # steps); the response says how many keyframes the next observation carries.
            keyframes, times, executed = robot.execute(r.actions, r.next_keyframes)
            r = session.step(keyframes, executed, capture_times=times)
            results.append(r)
    return results


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--server", default="127.0.0.1:50051")
    ap.add_argument("--chunks", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--wait-ready", type=float, default=0, metavar="S",
                    help="wait up to S seconds for the model to warm up first")
    args = ap.parse_args()
    with FareClient(args.server, api_key=os.environ.get("FARE_API_KEY") or None) as client:
        if args.wait_ready:
            client.wait_ready(args.wait_ready)
        for r in run_episode(client, args.chunks, args.seed):
            d = r.decision
            print(f"chunk {r.chunk_index}: {r.actions.shape[0]}x{r.actions.shape[1]} actions "
                  f"({r.pinned_steps} pinned steps left out), {r.timing.total_ms:.1f} ms, "
                  f"triggered={d['triggered']}, choice={d['choice']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
