"""Where do two commits' trainings of one run part? Trace every update of its first epoch, then compare traces.

Usage:
  PYTHONPATH=CHECKOUT/src python experiments/trace_updates.py RUN OUT.npz [STEPS]
  python experiments/trace_updates.py --compare A.npz B.npz

The first form retrains ``RUN``'s first epoch with whatever qcsane is importable (as
``experiments/retrain_first_epoch.py``; ``STEPS`` shortens the epoch, its random start and its test
round to that many steps and one test episode) and records, after every gradient update, a hash
of each agent's parameters and one of the critics', and the update's logged statistics. The
second names the first update after which the parameters differ, and which agents or the critics,
and counts the updates whose statistics differ. ``qcsane reproduce`` says *whether* an epoch is
retrained alike; this says *when* and *where* it stops being, to tell a change of the update
(from the first update on) from a rare last-bit difference carried across a spike threshold
(after thousands of equal updates). It patches ``Model.update``, which every commit since the
HalfCheetah study's has, so it runs on old code as is.
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path
from typing import Any

import numpy as np


def digest(tensors: Any) -> int:
    h = hashlib.md5()
    for t in tensors:
        h.update(t.detach().cpu().numpy().tobytes())
    return int(h.hexdigest()[:12], 16)


def trace(run: Path, out: Path, steps: int | None) -> None:
    from qcsane.model import Model

    sys.path.insert(0, str(Path(__file__).parent))  # the retrain of experiments/retrain_first_epoch.py
    from retrain_first_epoch import first_epoch

    overrides = None if steps is None else {"steps_per_epoch": steps, "start_steps": steps, "num_test_episodes": 1}
    found: dict[str, Any] = {}  # name -> array (Any: numpy's savez stub types its keywords as its own options)
    plain_update, done = Model.update, [0]

    def update(self: Any, batch: Any, noise: Any = None) -> Any:
        stats = plain_update(self, batch, noise)
        k = done[0]
        done[0] += 1
        params = list(self.actor.parameters())
        hashes = [digest(p[i] for p in params) for i in range(self.config.n_agents)]
        found[f"hash{k}"] = np.array([*hashes, digest(self.critic.parameters())], dtype=np.int64)
        for name, value in stats.items():
            found[f"stat{k}_{name}"] = value.detach().cpu().numpy()
        return stats

    Model.update = update  # type: ignore[method-assign]
    try:
        row = first_epoch(run, overrides)
    finally:
        Model.update = plain_update  # type: ignore[method-assign]
    np.savez(out, **found)
    tests = {k: v for k, v in row.items() if k.startswith("eval_return")}
    print(f"{out}: {done[0]} updates traced; test returns {tests}")


def compare(a_file: Path, b_file: Path) -> int:
    missing = [str(f) for f in (a_file, b_file) if not f.is_file()]
    if missing:
        print(f"no trace at {', '.join(missing)}", file=sys.stderr)
        return 2
    a, b = np.load(a_file), np.load(b_file)
    n = 0
    while f"hash{n}" in a.files and f"hash{n}" in b.files:
        n += 1
    first = next((k for k in range(n) if (a[f"hash{k}"] != b[f"hash{k}"]).any()), None)
    if first is None:
        print(f"parameters equal after each of the {n} updates both traced")
    else:
        parted = np.nonzero(a[f"hash{first}"] != b[f"hash{first}"])[0]
        agents = len(a[f"hash{first}"]) - 1
        names = [f"agent {i}" if i < agents else "the critics" for i in parted]
        print(f"parameters equal through update {first - 1}; after update {first} they differ in {', '.join(names)}")
    names = sorted({key.split("_", 1)[1] for key in a.files if key.startswith("stat0_")})
    for name in names:
        differ = [k for k in range(n) if not np.array_equal(a[f"stat{k}_{name}"], b[f"stat{k}_{name}"])]
        where = f" (first at update {differ[0]})" if differ else ""
        print(f"  {name}: differs in {len(differ)} of {n} updates{where}")
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--compare":
        sys.exit(compare(Path(sys.argv[2]), Path(sys.argv[3])))
    if len(sys.argv) not in (3, 4) or not (Path(sys.argv[1]) / "config.json").exists():
        sys.exit(__doc__)
    trace(Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]) if len(sys.argv) == 4 else None)
