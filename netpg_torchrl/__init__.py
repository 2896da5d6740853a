"""netpg-torchrl: networked policy gradient play for Markov potential games, in TorchRL.

The pieces, one concept per subpackage (layout of every TensorDict in the README):

* :mod:`netpg_torchrl.functional` -- the paper's equations as pure tensor functions.
* :mod:`netpg_torchrl.envs` -- the newsvendor game (TorchRL ``EnvBase`` and PettingZoo),
  a solvable finite game, and batching of user env factories.
* :mod:`netpg_torchrl.modules` -- coupled policy heads on belief tensors.
* :mod:`netpg_torchrl.graphs` -- communication topologies and consensus weights.
* :mod:`netpg_torchrl.transforms` -- the consensus transform on parameter copies.
* :mod:`netpg_torchrl.collectors` -- the two-horizon episodic collector.
* :mod:`netpg_torchrl.objectives` -- the NetPG loss and step sizes.
* :mod:`netpg_torchrl.trainers` -- Algorithm ``alg_DFP`` end to end over TorchRL pieces.
* :mod:`netpg_torchrl.fused` -- the same algorithm as one fused engine (newsvendor only).
* :mod:`netpg_torchrl.evaluation` -- team-value evaluation shared by every algorithm.
* :mod:`netpg_torchrl.baselines` -- IPPO / MAPPO on TorchRL's PPO losses.
* :mod:`netpg_torchrl.runs` -- the run layer: config, CLI, checkpoints, guards, logging.
"""

from netpg_torchrl.collectors import TwoHorizonCollector, lanes_for, sample_geometric
from netpg_torchrl.envs import FiniteMarkovPotentialGame, NewsvendorEnv, NewsvendorParallelEnv
from netpg_torchrl.fused import FusedNewsvendorNetPG, FusedRunSpec
from netpg_torchrl.graphs import CommunicationGraph, graph_from_name
from netpg_torchrl.modules import (
    CoupledCategoricalHead,
    CoupledGaussianHead,
    CoupledPolicy,
    InventoryLinearFeatures,
    MLPFeatures,
    make_belief_copies,
    make_coupled_policy,
    mellowmax,
    mellowmax_others,
)
from netpg_torchrl.objectives import (
    LearnedBaseline,
    LearnedBaselineLoss,
    NetPGLoss,
    PolynomialDecay,
)
from netpg_torchrl.runs import run_experiment
from netpg_torchrl.trainers import NetPGTrainer, make_dropin_netpg, make_newsvendor_netpg
from netpg_torchrl.transforms import ConsensusTransform, belief_error, consensus_mix

__version__ = "0.1.0"

__all__ = [
    "CommunicationGraph",
    "ConsensusTransform",
    "CoupledCategoricalHead",
    "CoupledGaussianHead",
    "CoupledPolicy",
    "FiniteMarkovPotentialGame",
    "FusedNewsvendorNetPG",
    "FusedRunSpec",
    "InventoryLinearFeatures",
    "LearnedBaseline",
    "LearnedBaselineLoss",
    "MLPFeatures",
    "NetPGLoss",
    "NetPGTrainer",
    "NewsvendorEnv",
    "NewsvendorParallelEnv",
    "PolynomialDecay",
    "TwoHorizonCollector",
    "belief_error",
    "consensus_mix",
    "graph_from_name",
    "lanes_for",
    "make_belief_copies",
    "make_coupled_policy",
    "make_dropin_netpg",
    "make_newsvendor_netpg",
    "mellowmax",
    "mellowmax_others",
    "run_experiment",
    "sample_geometric",
]
