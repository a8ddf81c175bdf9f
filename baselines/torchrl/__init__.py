"""torchrl baseline: trainer ``torchrl_ppo`` (:mod:`baselines.torchrl.ppo`).

Importing this package registers the name; torchrl and torch load only when it trains or a
saved policy first acts. (Inside this package ``import torchrl`` still means the library:
imports are absolute.)
"""

from baselines.torchrl.ppo import TorchRLPPOPolicy, TorchRLPPOTrainer

__all__ = ["TorchRLPPOPolicy", "TorchRLPPOTrainer"]
