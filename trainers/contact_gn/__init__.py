"""The contact-proposal trainer ``contact_gn`` (issue 8).

* :mod:`.solver`: matrix-free Gauss-Newton / Levenberg-Marquardt with conjugate gradient;
* :mod:`.template`: the differentiable template model (kinematic robot, a free rigid object
  or a hinged one, the table);
* :mod:`.residuals`: the task and physical-consistency residual terms;
* :mod:`.trainer`: the policy network, the randomised rollouts, the training loop (GN, Adam,
  GD) and the MuJoCo deployment (:class:`~trainers.contact_gn.trainer.ContactGNPolicy`).

* :mod:`.penalty`: the soft-contact baseline of the paper (no proposals);
* :mod:`.agreement`: proposed contact forces against MuJoCo's.

It trains on CubeTwoFinger, CubeGrasp, CubeReorient, CubeFlipX/Y/Z and WheelTurn and deploys
in MuJoCo; ``leaderboards/bench_contact_gn.py`` measures it against the issue's targets (the
README and the leaderboard have the figures: the speed and success targets are not met;
``STUDY.md`` beside this file records everything tried since, run by run).
"""
