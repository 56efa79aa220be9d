"""Sweeps: a YAML spec of trials (:mod:`.spec`), one trial's training and studies (:mod:`.trial`),
and the backends that run them here or on a Ray cluster (:mod:`.runner`)."""

from qcsane.sweep.runner import Outcome, run_sweep
from qcsane.sweep.spec import Spec, SpecError, Trial, load_spec, parse_spec
from qcsane.sweep.trial import run_trial, sweep_status, trial_status

__all__ = [
    "Outcome",
    "Spec",
    "SpecError",
    "Trial",
    "load_spec",
    "parse_spec",
    "run_sweep",
    "run_trial",
    "sweep_status",
    "trial_status",
]
