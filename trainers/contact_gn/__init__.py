"""The contact-proposal trainer ``contact_gn`` (issue 8; in progress).

* :mod:`.solver`: matrix-free Gauss-Newton / Levenberg-Marquardt with conjugate gradient;
* :mod:`.template`: the differentiable template model (kinematic robot, rigid object, table);
* :mod:`.residuals`: the task and physical-consistency residual terms;
* :mod:`.trainer`: the policy network, the randomised rollouts, the training loop (GN, Adam,
  GD) and the MuJoCo deployment (:class:`~trainers.contact_gn.trainer.ContactGNPolicy`).

Status: it trains and deploys end to end, but its speed and success targets have not been
measured yet, and the soft-contact baseline and WheelTurn's hinged wheel are not written.
"""
