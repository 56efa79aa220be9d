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
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np


def digest(tensors: Any) -> int:
    h = hashlib.md5()
    for t in tensors:
        h.update(t.detach().cpu().numpy().tobytes())
    return int(h.hexdigest()[:12], 16)


def trace(run: Path, out: Path, steps: int | None) -> None:
    try:
        from qcsane.algorithm import QCSANE
    except ImportError:  # commits before the algorithm had its own module (e.g. the Hopper ablation's 1dc2ec9)
        from qcsane.api import QCSANE  # type: ignore[no-redef]
    from qcsane.config import Config
    from qcsane.model import Model
    from qcsane.runtime import Runtime

    info = json.loads((run / "config.json").read_text())
    config = dict(info["config"])
    if steps is not None:
        config.update(steps_per_epoch=steps, start_steps=steps, num_test_episodes=1)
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
    rows: list[dict[str, Any]] = []

    def first_epoch_only(row: dict[str, Any]) -> bool:
        rows.append(dict(row))
        return False

    with tempfile.TemporaryDirectory(prefix="qcsane-trace-") as tmp:
        agent = QCSANE(info["env"]["env_id"], Config.from_dict(config), Runtime(**info.get("runtime", {})))
        agent.learn(callback=first_epoch_only, run_dir=Path(tmp) / "run", tensorboard=False)
    np.savez(out, **found)
    tests = {k: v for k, v in rows[0].items() if k.startswith("eval_return")}
    print(f"{out}: {done[0]} updates traced; test returns {tests}")


def compare(a_file: Path, b_file: Path) -> int:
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
