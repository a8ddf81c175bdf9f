"""Stable-Baselines3 baselines: trainers ``sb3_ppo``, ``sb3_sac``, ``sb3_td3``, ``sb3_her``.

See :mod:`baselines.sb3.trainers`. Importing this package registers the names; SB3 and torch
load only when a trainer trains or a saved policy first acts.
"""

from baselines.sb3.policy import SB3Policy
from baselines.sb3.trainers import TRAINERS, HERTrainer, PPOTrainer, SACTrainer, TD3Trainer

__all__ = ["TRAINERS", "HERTrainer", "PPOTrainer", "SACTrainer", "SB3Policy", "TD3Trainer"]
