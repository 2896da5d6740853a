"""Coupled policy heads conditioned on belief tensors (eq. ``eq_policy``) and parameter copies."""

from netpg_torchrl.functional.policy import mellowmax, mellowmax_others
from netpg_torchrl.modules.beliefs import (
    BeliefInit,
    diagonal_mask,
    grad_to_diagonal,
    make_belief_copies,
    paper_parameters,
    true_parameters,
)
from netpg_torchrl.modules.coupled_categorical import CoupledCategoricalHead, sample_categorical
from netpg_torchrl.modules.coupled_gaussian import CoupledGaussianHead
from netpg_torchrl.modules.features import InventoryLinearFeatures, MLPFeatures, stack_module_params
from netpg_torchrl.modules.from_specs import find_agent_group, make_coupled_policy
from netpg_torchrl.modules.policy import POLICY_VIEWS, CoupledPolicy, PolicyView
from netpg_torchrl.modules.table_sampling import SAMPLERS, TableSampledHead

__all__ = [
    "POLICY_VIEWS",
    "SAMPLERS",
    "BeliefInit",
    "CoupledCategoricalHead",
    "CoupledGaussianHead",
    "CoupledPolicy",
    "InventoryLinearFeatures",
    "MLPFeatures",
    "PolicyView",
    "TableSampledHead",
    "diagonal_mask",
    "find_agent_group",
    "grad_to_diagonal",
    "make_belief_copies",
    "make_coupled_policy",
    "mellowmax",
    "mellowmax_others",
    "paper_parameters",
    "sample_categorical",
    "stack_module_params",
    "true_parameters",
]
