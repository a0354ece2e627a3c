"""Policy-search learning of DMP grasps: PI², PI^BB, PoWER and eNAC, and the loop that drives them.

Notation (fixed for the whole package; ``docs/algorithms.md#policy-search`` has the equations and references):

- ``D = 6`` dimensions ``d`` (x, y, z, roll, pitch, yaw), ``K`` basis functions per dimension, ``N`` time
  steps ``t_0 … t_{N−1}`` of the DMP's roll-out grid (``Dmp.times()``), step ``dt``.
- The policy is ``θ`` (``D × K`` weights) and ``g`` (the goal, ``D``): :class:`Policy`. Learners that
  learn the goal see the flat vector ``[vec θ, g]`` (:meth:`Policy.vector`).
- ``g_t`` (``K``) is the basis vector at step ``t`` (``Dmp.features()``, the same for every ``d``);
  ``ψ_j(t)`` the raw Gaussian kernel ``j``; ``G`` (``N × K``) the weight response
  (``Dmp.weight_response()``): one dimension's trajectory moves by ``G δθ_d`` when its weights move by
  ``δθ_d``. Together they are a :class:`PolicyBasis`.
- Roll-out ``k`` of ``B`` (:class:`RollOuts`) ran ``θ_k = θ + ε_k`` and ``g_k = g + ε^g_k``; for eNAC it ran
  the mean trajectory plus per-step action noise. ``ε`` is always recomputed against the *current* mean,
  so roll-outs kept from the previous update are used exactly like new ones.
- Costs (:class:`Costs`): the task returns *state costs only*: ``q_{t,k}`` per step (already integrated over
  the step, i.e. including ``dt``) and a terminal cost ``φ_k``. The learners add the control cost
  ``½ θᵀRθ dt`` per step with ``R = r I_K`` per dimension (``r`` = ``Costs.control_weight``), so PI² can use
  its projected form ``½ (θ + M_t ε)ᵀ R (θ + M_t ε)``. The total cost of a roll-out is
  ``J_k = φ_k + Σ_t q_{t,k} + N dt ½ r ‖θ_k‖²``.
- Exploration decays linearly with the update ``i``: ``γ_i = max((U_max − i)/U_max, 0.1)``. ``γ`` scales
  the *variance* (``Σ_i = γ_i Σ_init``, as in the paper), so standard deviations scale with ``√γ_i``.

Modules: :mod:`.policy` (policy and its basis), :mod:`.rollouts` (roll-outs, costs, input checks),
:mod:`.exploration` (units, decay, sampling), :mod:`.pi2`, :mod:`.pibb`, :mod:`.power`, :mod:`.enac`
(the pure updates; each is registered in ``common.vocabulary.LEARNERS``, which says how it explores and
what it can learn), :mod:`.task` (what the loop calls), :mod:`.loop` (the learning loop, its resumable
state, and the registry's learners resolved to their modules), :mod:`.viapoint` (a cheap analytic task).
"""

from avatar_station.learning.enac import EnacGradient, EnacSettings, enac_gradient, enac_update, goal_response
from avatar_station.learning.exploration import (
    ActionNoise,
    ExplorationSettings,
    decay,
    peak_deviation_std,
    sample_actions,
    sample_parameters,
    weight_std,
)
from avatar_station.learning.loop import (
    LearnerImplementation,
    LearningLoop,
    LoopResult,
    LoopSettings,
    UpdateReport,
    learner_implementation,
    learner_update,
)
from avatar_station.learning.pi2 import Pi2Settings, pi2_update
from avatar_station.learning.pibb import PibbSettings, pibb_update
from avatar_station.learning.policy import Policy, PolicyBasis
from avatar_station.learning.power import (
    PowerSettings,
    power_returns,
    power_update,
    power_update_from_returns,
)
from avatar_station.learning.rollouts import Costs, RollOuts, cost_weights, total_costs
from avatar_station.learning.task import GoalBounds, Task, TaskResult

__all__ = [
    "ActionNoise",
    "Costs",
    "EnacGradient",
    "EnacSettings",
    "ExplorationSettings",
    "GoalBounds",
    "LearnerImplementation",
    "LearningLoop",
    "LoopResult",
    "LoopSettings",
    "Pi2Settings",
    "PibbSettings",
    "Policy",
    "PolicyBasis",
    "PowerSettings",
    "RollOuts",
    "Task",
    "TaskResult",
    "UpdateReport",
    "cost_weights",
    "decay",
    "enac_gradient",
    "enac_update",
    "goal_response",
    "learner_implementation",
    "learner_update",
    "peak_deviation_std",
    "pi2_update",
    "pibb_update",
    "power_returns",
    "power_update",
    "power_update_from_returns",
    "sample_actions",
    "sample_parameters",
    "total_costs",
    "weight_std",
]
