"""The paper's equations as pure tensor functions: the one home of the math both engines share.

In the style of TorchRL's ``objectives/value/functional.py``: no modules, no state, no
RNG. The TensorDict modules (heads, loss, transforms), the fused engine and the
benchmarks' synchronous reference all import from here, so no equation is written twice.

* :mod:`~netpg_torchrl.functional.policy` -- eq. ``eq_policy``: mellowmax and the coupled
  logits, with the floored exp helpers that keep torch's CPU ``exp`` on its fast path;
* :mod:`~netpg_torchrl.functional.score` -- the closed-form score of the paper's policy;
* :mod:`~netpg_torchrl.functional.sampling` -- drawing from the paper's policy with
  pre-shifted tables (the fused engine and :class:`~netpg_torchrl.modules.TableSampledHead`);
* :mod:`~netpg_torchrl.functional.returns` -- ``hat R_i`` (eqs. ``eq_r_info``-``eq_r_end_2``)
  and the gradient's unbiased scale ``1/(1-gamma)``;
* :mod:`~netpg_torchrl.functional.schedule` -- ``alpha_t = alpha_0 / t^beta`` (Assumption ``as_step``),
  the normalised step and gradient clipping of the drop-in path;
* :mod:`~netpg_torchrl.functional.metrics` -- the reported metrics, the gradient norm and
  the belief error.
"""

from netpg_torchrl.functional.metrics import (
    METRICS,
    TRAINER_METRICS,
    belief_error_from_sq,
    belief_sq_distance,
    cut_fraction,
    mean_holder_norm,
    own_sq_norm,
    relative_belief_error,
)
from netpg_torchrl.functional.policy import (
    EXP_FLOOR,
    coupled_logits,
    floored_logsumexp,
    floored_softmax,
    mellowmax,
    mellowmax_others,
    others_index,
    own_coupled_logits,
    own_mellowmax_others,
)
from netpg_torchrl.functional.returns import ESTIMATORS, estimate_return, gradient_scale
from netpg_torchrl.functional.sampling import (
    FAST_SPAN,
    SamplingTables,
    sample_actions,
    sampling_tables,
)
from netpg_torchrl.functional.schedule import (
    STEP_RULES,
    check_beta,
    check_step_rule,
    clip_factor,
    grad_norm_growth,
    normalizer,
    running_sq_norm,
    step_size,
)
from netpg_torchrl.functional.score import paper_features_bl, paper_score_bl

__all__ = [
    "METRICS",
    "STEP_RULES",
    "TRAINER_METRICS",
    "check_step_rule",
    "clip_factor",
    "cut_fraction",
    "grad_norm_growth",
    "normalizer",
    "own_sq_norm",
    "relative_belief_error",
    "running_sq_norm",
    "belief_error_from_sq",
    "belief_sq_distance",
    "check_beta",
    "coupled_logits",
    "own_coupled_logits",
    "own_mellowmax_others",
    "mean_holder_norm",
    "step_size",
    "ESTIMATORS",
    "EXP_FLOOR",
    "FAST_SPAN",
    "SamplingTables",
    "estimate_return",
    "floored_logsumexp",
    "floored_softmax",
    "gradient_scale",
    "mellowmax",
    "mellowmax_others",
    "others_index",
    "paper_features_bl",
    "paper_score_bl",
    "sample_actions",
    "sampling_tables",
]
