"""``contact_gn``'s ``target_limit``: the commands keep the joints' targets inside the
actuators' control ranges, as MuJoCo clips them, in training and deployment alike."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

import dexenvs  # noqa: E402,F401
from trainers.contact_gn.trainer import limit_command, template_for  # noqa: E402

ENV = "dexenvs/CubeTwoFinger-v1"
LINKS = ("rh_ffdistal", "rh_thdistal")


@pytest.fixture(scope="module")
def templates(two_finger_env):
    return (template_for(two_finger_env, LINKS, "float64", servo_lag=True),
            template_for(two_finger_env, LINKS, "float64", servo_lag=True, target_limit=True))


def test_a_command_stops_the_target_at_the_range_edge(templates):
    free, limited = templates
    assert free.target_range is None
    low, high = limited.target_range
    n = limited.n_joints
    # every joint 0.01 rad below the top of its range, its servo lagging 0.005 rad behind the
    # target; commanded upwards at the speed limit (its previous command too, so no
    # acceleration limit cuts in)
    q = (high - 0.015)[None]
    lag = torch.full((1, n), 0.005, dtype=torch.float64)
    up = limited.vel_limit[None].clone()
    want = free.dt * up
    assert torch.all(want > 0.01)  # a free step would carry the target past the edge
    qdot = limit_command(limited, up, up, q, lag)
    torch.testing.assert_close(q + lag + limited.dt * qdot, high[None].expand(1, n))
    # the free template lets it pass, and so does the limited one without the joints
    torch.testing.assert_close(limit_command(free, up, up, q, lag), up)
    torch.testing.assert_close(limit_command(limited, up, up), up)
    # a command away from the edge, and any command well inside the range, is untouched
    torch.testing.assert_close(limit_command(limited, -up, -up, q, lag), -up)
    mid = (0.5 * (low + high))[None]
    torch.testing.assert_close(limit_command(limited, 0.1 * up, 0.1 * up, mid, None),
                               0.1 * up)
    # a target already past the edge is not pushed back (no command beyond zero is forced)
    past = (high + 0.02)[None]
    cut = limit_command(limited, up, up, past, None)
    torch.testing.assert_close(cut, torch.zeros_like(cut))
    torch.testing.assert_close(limit_command(limited, -up, -up, past, None), -up)


def test_target_limit_trains_deploys_and_reloads(tiny_reloaded, acts):
    policy, again = tiny_reloaded(servo_lag=True, robot_state="commanded", target_limit=True)
    assert policy.target_limit
    assert again.target_limit

    def with_target_range(p, _action):
        assert p.template.target_range is not None

    acts(again, 3, with_target_range)
