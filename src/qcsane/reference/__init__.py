"""The reference QC_SANE: the published structure, written plainly; the specification of the fast paths.

* :mod:`.update`: one module per agent, time step by time step, one critic at a time, one
  Adam per agent, a Python Polyak loop; eq. (2)-(3) and Algorithm 1's update, every formula
  written out again, independently of the package (neurons, surrogate gradients, losses).
* :mod:`.loop`: Algorithm 1 itself, top to bottom (``qcsane reference --env ...``).

It imports no network, kernel or model code of the package (only its Config, environment
maker and seed streams), so it runs on its own. ``tests/test_reference.py`` holds
:meth:`qcsane.model.Model.update` equal to :meth:`ReferenceQCSANE.update` and ``qcsane train
--backend stacked`` equal to :func:`train`; ``tests/test_parity.py`` holds both actors equal
to the published actor's golden vectors; ``qcsane bench`` times the update as the baseline.
"""

from qcsane.reference.loop import train
from qcsane.reference.update import Critic, MLPAgent, PopSANAgent, ReferenceQCSANE

__all__ = ["Critic", "MLPAgent", "PopSANAgent", "ReferenceQCSANE", "train"]
