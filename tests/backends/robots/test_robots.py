"""The robot description files: the Go2 file's numbers."""

from __future__ import annotations

import pytest
from lapp_backends.robots import load_robot

from lapp_cli.state import schema_for

pytestmark = pytest.mark.unit


def test_go2_file_has_the_facts() -> None:
    robot = load_robot("go2")
    assert robot.joint_names == tuple(f"{j}_joint" for j in schema_for("go2")["joint_pos"].labels)
    assert robot.total_mass == pytest.approx(6.921 + 4 * (0.678 + 1.152 + 0.241352))
    limits = [j.torque_limit for j in robot.actuated_joints]
    assert limits == [23.7, 23.7, 45.43] * 4
    assert all(j.damping == 0 and j.frictionloss == 0 and j.armature == 0.01 for j in robot.actuated_joints)
    foot = robot.geom("FL_foot")
    assert foot.is_foot and foot.size == (0.022,) and foot.contact.condim == 3
    assert foot.contact.solimp == (0.9, 0.95, 0.001) and foot.contact.solref == (0.02, 1.0)
    assert foot.contact.friction[0] == 1.0
    assert robot.body("RL_thigh").joint.range == (-0.5236, 4.5379)  # type: ignore[union-attr]
