"""Plug-in trainers behind one API (:mod:`trainers.api`).

::

    import trainers

    trainer = trainers.make("random", action_mode="joint_delta")
    policy = trainer.fit("dexenvs/CubeTwoFinger-v1", trainers.Budget(seconds=60), seed=0)
    policy.save("outputs/random-policy")
    policy = trainers.load_policy("outputs/random-policy")

``trainers.names()`` lists the registered trainers; importing this package registers the
reference trainers ``random`` and ``zero`` (:mod:`trainers.reference`) and the scripted
experts' ``expert`` (:mod:`trainers.expert`) and the RL baselines ``sb3_ppo``, ``sb3_sac``,
``sb3_td3``, ``sb3_her`` (:mod:`baselines.sb3`) and ``torchrl_ppo`` (:mod:`baselines.torchrl`),
which the registry imports on first use (``names()``, ``get()``); their heavy libraries load
only when they train.
"""

from trainers import expert, reference  # noqa: F401  (register "expert", "random", "zero")
from trainers.api import (
    FORMAT,
    FORMAT_VERSION,
    TRAINING_SEED_LIMIT,
    BasePolicy,
    Budget,
    CheckpointError,
    Policy,
    Trainer,
    config_fields,
    get,
    latest_checkpoint,
    load_checkpoint,
    load_policy,
    make,
    names,
    parse_overrides,
    read_manifest,
    register,
    save_checkpoint,
)

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "TRAINING_SEED_LIMIT",
    "BasePolicy",
    "Budget",
    "CheckpointError",
    "Policy",
    "Trainer",
    "config_fields",
    "get",
    "latest_checkpoint",
    "load_checkpoint",
    "load_policy",
    "make",
    "names",
    "parse_overrides",
    "read_manifest",
    "register",
    "save_checkpoint",
]
