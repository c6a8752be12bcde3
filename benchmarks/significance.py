"""How often an ablation table calls two rows different: simulated Meta-World cells, as JSON.

Each simulated cell has S seeds; a seed's success probability is the row's, plus a seed-to-seed
deviation (sd `seed_sd`), plus a small drift per evaluation; every evaluation rolls out the same
`episodes` initial states. Two rows of equal probability measure the false-positive rate (should
be about 5% or less); rows 20 points apart measure the power. Both are read from the table itself
(`tied_with_best`), so they are what `arpctl ablate` prints.

  python benchmarks/significance.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from arpctl.ablate.significance import episode_sample
from arpctl.ablate.tables import AblationTable, Column


def simulated_cell(rng, p: float, seeds: int, seed_sd: float, evaluations: int, episodes: int) -> list:
    samples = []
    for seed in range(seeds):
        p_seed = np.clip(p + rng.normal(0, seed_sd), 0.02, 0.98)
        p_eval = np.clip(p_seed + rng.normal(0, 0.05, size=(evaluations, 1)), 0, 1)
        samples.append(episode_sample(seed, (rng.random((evaluations, episodes)) < p_eval).astype(int).tolist()))
    return samples


def called_different(rng, gap: float, seeds: int, seed_sd: float, evaluations: int, episodes: int) -> bool:
    samples = {("best", "t"): simulated_cell(rng, 0.6, seeds, seed_sd, evaluations, episodes),
               ("other", "t"): simulated_cell(rng, 0.6 - gap, seeds, seed_sd, evaluations, episodes)}
    values = {key: [s.statistic() for s in cell] for key, cell in samples.items()}
    table = AblationTable("sim", "", ["best", "other"], [Column("t")], values=values, samples=samples)
    cells = table.cells()
    loser = "other" if cells["best", "t"].best else "best"
    return cells[loser, "t"].tied is False


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer simulated tables (a rougher rate)")
    args = ap.parse_args()
    sims = 60 if args.quick else 300
    evaluations, episodes = 10, 20
    rng = np.random.default_rng(0)
    results = []
    start = time.perf_counter()
    for seed_sd in (0.0, 0.1):
        for seeds in (2, 3, 5):
            row = {"seeds": seeds, "episodes": episodes, "evaluations": evaluations, "seed_sd": seed_sd}
            for name, gap in (("false_positive_rate", 0.0), ("power_at_20_points", 0.2)):
                hits = sum(called_different(rng, gap, seeds, seed_sd, evaluations, episodes) for _ in range(sims))
                row[name] = round(hits / sims, 3)
            results.append(row)
    elapsed = time.perf_counter() - start
    print(json.dumps({"benchmark": "significance", "simulated_tables_per_setting": sims,
                      "seconds_per_table": round(elapsed / (len(results) * 2 * sims), 4), "results": results},
                     indent=2))


if __name__ == "__main__":
    main()
