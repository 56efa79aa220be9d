"""The bridge from a :class:`~qcsane.model.Model` to the reference's published layout.

:mod:`qcsane.reference` is the specification and imports nothing of the fast library; this
module copies a model's weights into a :class:`~qcsane.reference.ReferenceQCSANE`, for the
equality tests and the bench's baseline. Nothing else in the library needs it.
"""

from __future__ import annotations

from qcsane.model import Model
from qcsane.reference import ReferenceQCSANE


def to_reference(model: Model) -> ReferenceQCSANE:
    """A reference QC_SANE holding ``model``'s weights (every agent and critic) and its selected agent."""
    c, s = model.config, model.spec
    param = next(model.actor.parameters())
    ref = ReferenceQCSANE(s.obs_dim, s.act_dim, model.actor.act_limit, c, param.dtype, param.device)
    ref.load_published(
        [model.actor.member_state(i) for i in range(c.n_agents)],
        [model.critic.member_state(j) for j in range(c.n_critics)],
        [model.critic_target.member_state(j) for j in range(c.n_critics)],
        None if model.log_alpha is None else float(model.log_alpha.detach()[0]),
    )
    ref.selected = model.selected
    return ref
