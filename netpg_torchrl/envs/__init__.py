from netpg_torchrl.envs.newsvendor_math import newsvendor_reward, newsvendor_step

__all__ = ["newsvendor_step", "newsvendor_reward"]
