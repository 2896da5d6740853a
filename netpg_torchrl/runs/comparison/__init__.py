"""The baseline comparison's shared runners: settings, drivers, the progress loop, trials, summary."""

from netpg_torchrl.runs.comparison.drivers import (
    Driver,
    DropinNetPGDriver,
    FusedNetPGDriver,
    PPODriver,
    nv_evaluate_copies,
)
from netpg_torchrl.runs.comparison.envs import (
    NEWSVENDOR,
    BalanceHeuristic,
    balance_fn,
    nv_dropin_fn,
    nv_eval_fn,
    nv_optimal_value,
    nv_train_fn,
    references,
)
from netpg_torchrl.runs.comparison.progress import (
    Clock,
    checkpoint_due,
    fraction_done,
    run_on_progress,
)
from netpg_torchrl.runs.comparison.settings import ComparisonSettings, EnvBudget
from netpg_torchrl.runs.comparison.summary import (
    ALGO_LABEL,
    aggregate,
    env_settings,
    markdown,
    summarize_algo,
    targets,
)
from netpg_torchrl.runs.comparison.trials import (
    REFERENCES,
    dropin_kwargs,
    dropin_label,
    plan_trials,
    ppo_config,
    run_trial,
    run_trial_record,
    trial_kind,
    trial_name,
)

__all__ = [
    "ALGO_LABEL",
    "NEWSVENDOR",
    "REFERENCES",
    "BalanceHeuristic",
    "Clock",
    "ComparisonSettings",
    "DropinNetPGDriver",
    "Driver",
    "EnvBudget",
    "FusedNetPGDriver",
    "PPODriver",
    "aggregate",
    "balance_fn",
    "checkpoint_due",
    "env_settings",
    "markdown",
    "dropin_kwargs",
    "dropin_label",
    "nv_dropin_fn",
    "nv_eval_fn",
    "nv_evaluate_copies",
    "nv_optimal_value",
    "nv_train_fn",
    "plan_trials",
    "ppo_config",
    "fraction_done",
    "references",
    "run_on_progress",
    "run_trial",
    "run_trial_record",
    "summarize_algo",
    "targets",
    "trial_kind",
    "trial_name",
]
