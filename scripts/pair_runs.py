#!/usr/bin/env python3
"""Pairs two `fare-lab bench-effect` runs seed by seed: one variant of one run's
episodes.jsonl against one variant of another's, for a variant run on its own (e.g. FaRe with a
calibrated threshold) against the base of an earlier run on the same seeds (base reads no FaRe
setting, so its episodes are the same). Prints the paired difference of success with a 95%
bootstrap interval (10 000 resamples over the shared seeds, seeded 0) and the exact two-sided
McNemar p on the discordant pairs: the definitions bench-effect's own table uses.

    scripts/pair_runs.py BASE_RUN_DIR OTHER_RUN_DIR [--base-variant base] [--variant fare]

Standard library only.
"""

import argparse
import json
import math
import random
from pathlib import Path

RESAMPLES = 10_000


def outcomes(run: Path, variant: str) -> dict:
    """seed -> success of `variant`'s episodes in the run's episodes.jsonl."""
    out = {}
    with open(run / "episodes.jsonl") as f:
        for line in f:
            e = json.loads(line)
            if e["variant"] == variant:
                out[e["seed"]] = bool(e["success"])
    if not out:
        raise SystemExit(f"{run}/episodes.jsonl has no episodes of variant {variant!r}")
    return out


def mcnemar(wins: int, losses: int) -> float:
    """Exact two-sided binomial test of wins against losses (p = 1/2)."""
    k = wins + losses
    if k == 0:
        return 1.0
    tail = sum(math.comb(k, i) for i in range(min(wins, losses) + 1))
    return min(1.0, 2 * tail / 2**k)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("base_run", type=Path)
    ap.add_argument("other_run", type=Path)
    ap.add_argument("--base-variant", default="base")
    ap.add_argument("--variant", default="fare")
    a = ap.parse_args()
    base = outcomes(a.base_run, a.base_variant)
    other = outcomes(a.other_run, a.variant)
    seeds = sorted(set(base) & set(other))
    if not seeds:
        raise SystemExit("the two runs share no seed")
    n = len(seeds)
    d = [int(other[s]) - int(base[s]) for s in seeds]
    wins, losses = d.count(1), d.count(-1)
    rng = random.Random(0)
    boot = sorted(sum(d[rng.randrange(n)] for _ in range(n)) / n for _ in range(RESAMPLES))
    lo, hi = boot[int(0.025 * RESAMPLES) - 1], boot[int(0.975 * RESAMPLES) - 1]
    print(
        f"seeds {seeds[0]}..{seeds[-1]} (n={n}): {a.base_variant} {sum(base[s] for s in seeds)}, "
        f"{a.variant} {sum(other[s] for s in seeds)}; difference {sum(d) / n:+.3f} "
        f"(95% CI {lo:+.3f}, {hi:+.3f}), wins/losses {wins}/{losses}, McNemar p = {mcnemar(wins, losses):.3f}"
    )


if __name__ == "__main__":
    main()
