"""Training loops: Algorithm ``alg_DFP`` over TorchRL components."""

from netpg_torchrl.trainers.netpg import METRICS, NetPGTrainer, holder_gradient_norm
from netpg_torchrl.trainers.newsvendor import make_newsvendor_netpg, seed_streams

__all__ = [
    "METRICS",
    "NetPGTrainer",
    "holder_gradient_norm",
    "make_newsvendor_netpg",
    "seed_streams",
]
