"""How far one bf16 update lands from the fp32 update, from identical state (Walker2d sizes, the default config).

Usage: python experiments/bf16_update_error.py [STEPS]
Prints, for the first update and after STEPS updates on the same batches and noise, the relative
difference |x_bf16 - x_fp32| / |x_fp32| of every parameter's gradient (first update) and of the
change of all parameters, for the actors and the critics separately.
"""

from __future__ import annotations

import sys

import torch

from qcsane import Config, Model, Runtime
from qcsane.bench import random_batch
from qcsane.envs import SpaceSpec


def flat(tensors) -> torch.Tensor:
    return torch.cat([t.detach().flatten() for t in tensors])


def main(steps: int = 20) -> None:
    torch.set_num_threads(2)
    spec = SpaceSpec("Walker2d-v5", 17, 6, (-1.0,) * 6, (1.0,) * 6)
    models = {p: Model(spec, Config(seed=0), Runtime("cpu", "stacked", p)) for p in ("fp32", "bf16")}
    start = {p: (flat(m.actor_params), flat(m.critic_params)) for p, m in models.items()}
    grads = {}
    for step in range(steps):
        data = random_batch(spec, 256, seed=step, done_fraction=0.01)
        noise = models["fp32"].draw_noise(256)
        for p, m in models.items():
            m.update(data, noise)
            if step == 0:
                grads[p] = (flat(q.grad for q in m.actor_params), flat(q.grad for q in m.critic_params))
        if step in (0, steps - 1):
            for part, i in (("actors", 0), ("critics", 1)):
                change = {
                    p: (flat(m.actor_params if i == 0 else m.critic_params) - start[p][i]) for p, m in models.items()
                }
                rel = float((change["bf16"] - change["fp32"]).norm() / change["fp32"].norm())
                line = f"after {step + 1:>3} update(s), {part:<7}: parameter change differs by {rel:.4f} (relative)"
                if step == 0:
                    g = float((grads["bf16"][i] - grads["fp32"][i]).norm() / grads["fp32"][i].norm())
                    line += f"; gradient differs by {g:.4f}"
                print(line)


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 20)
