"""The contact-proposal trainer (issue 8), in progress: the matrix-free Gauss-Newton solver
(:mod:`.solver`), the differentiable template model (:mod:`.template`) and the residual terms
(:mod:`.residuals`). The policy network, the training loop and the MuJoCo deployment that make
it the registered trainer ``contact_gn`` are not written yet, so nothing is registered.
"""
