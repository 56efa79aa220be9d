# The attack study on the ablation's models (issue 20): QC_SANE, PopSAN and SAC of experiments/ablation.yaml,
# their best models attacked (every method at eps 0.025-0.1 in normalised units) and shifted (mass, friction,
# gain x0.5-1.5, actuator noise 0.1-0.3) right after training, in the same trial directories (a trained trial is reused, not retrained).
# The budget of docs/results/attacks.md (3 episodes per cell, 5 attack steps, 4 SPSA pairs / RS candidates).
#   qcsane sweep experiments/attacks.yaml --workers 2
extends: ablation.yaml
grid:
  seed: [0, 1, 2, 3]
  variant: [qc-sane, popsan, sac]
studies:                         # replaced whole by extends: the ablation's two first, so a trial trained here is complete
  evaluate: {episodes: 10}
  robustness: {sigmas: [1.0, 0.8, 0.6, 0.4, 0.2], seeds: 10, episodes: 2}
  attack: {eps: [0.025, 0.05, 0.1], episodes: 3, steps: 5, samples: 4}
  shift: {mass: [0.5, 0.75, 1.25, 1.5], friction: [0.5, 0.75, 1.25, 1.5], gain: [0.5, 0.75, 1.25, 1.5], episodes: 3}
smoke:
  grid: {seed: [0], variant: [qc-sane, sac]}
  studies:
    attack: {eps: [0.05], episodes: 1, steps: 1, samples: 2}
    shift: {mass: [0.5], friction: [1.5], gain: [0.5], episodes: 1}
