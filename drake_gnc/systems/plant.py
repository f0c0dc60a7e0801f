"""The quadrotor (paper Eq. 20) as Drake C++ systems: a MultibodyPlant rigid body driven by
four Drake `Propeller`s behind a `Saturation` (a rotor gives no negative thrust and at most
`rotor_max_thrust`), so the plant's hot path has no Python. The mixer that turns the
controller's [f, tau] into rotor thrusts is the controller's (`controller.allocate`).

Plant state (13): quaternion
(w, x, y, z) of R (body to map), position (m), angular velocity in the map frame (rad/s),
velocity (m/s). The body is registered with the SceneGraph for visualisation.
"""

from __future__ import annotations

import numpy as np
from pydrake.geometry import Box, Cylinder, Sphere
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph, Propeller, PropellerInfo
from pydrake.multibody.tree import SpatialInertia, UnitInertia
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import FirstOrderLowPassFilter, Saturation

BODY = "quadrotor"


def allocation_matrix(arm, moment_ratio):
    """[f, tau_x, tau_y, tau_z] = M @ rotor thrusts, rotors on +x, +y, -x, -y ("+" frame)."""
    M = np.zeros((4, 4))
    for k, (x, y, spin) in enumerate(_rotors(arm)):
        M[:, k] = [1.0, y, -x, spin * moment_ratio]
    return M


def _rotors(arm):
    return [(arm, 0.0, 1.0), (0.0, arm, -1.0), (-arm, 0.0, 1.0), (0.0, -arm, -1.0)]


def add_rigid_body(builder, vehicle):
    """The quadrotor's rigid body with its geometry, registered with a SceneGraph; returns
    (plant, scene_graph, body). Alone, it is the model a replay visualises."""
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
    m = vehicle.mass_kg
    J = np.array(vehicle.inertia_kg_m2)
    body = plant.AddRigidBody(BODY, SpatialInertia(m, np.zeros(3), UnitInertia(*(J / m))))
    _register_shape(plant, body, vehicle.arm_length_m)
    plant.mutable_gravity_field().set_gravity_vector([0.0, 0.0, -vehicle.gravity_m_s2])
    plant.Finalize()
    plant.set_name("plant")
    return plant, scene_graph, body


def add_quadrotor(builder, vehicle):
    """Add plant, scene graph and rotors; returns (plant, scene_graph, rotors): `rotors` the
    C++ system that stands for the rotors, its input the four rotor thrust commands (N) and
    its output the thrusts they give: the commands limited to [0, rotor_max_thrust] (a
    Saturation), and with `motor_time_constant` > 0 each following its limited command with
    that first-order lag (a sub-diagram with Drake's FirstOrderLowPassFilter). The plant's
    thrust and yaw moment per unit of it are the model's x (1 + thrust_error, moment_error)."""
    plant, scene_graph, body = add_rigid_body(builder, vehicle)
    thrust = 1.0 + vehicle.thrust_error
    moment = vehicle.moment_ratio_m * (1.0 + vehicle.moment_error)  # both per unit command
    props = builder.AddSystem(
        Propeller(
            [
                PropellerInfo(body.index(), RigidTransform([x, y, 0.0]), thrust, spin * moment)
                for x, y, spin in _rotors(vehicle.arm_length_m)
            ]
        )
    )
    props.set_name("propellers")
    builder.Connect(
        props.get_spatial_forces_output_port(), plant.get_applied_spatial_force_input_port()
    )
    builder.Connect(plant.get_body_poses_output_port(), props.get_body_poses_input_port())
    rotors = builder.AddSystem(rotor_dynamics(vehicle))
    builder.Connect(rotors.get_output_port(), props.get_command_input_port())
    return plant, scene_graph, rotors


def rotor_dynamics(vehicle):
    """The rotors between command and thrust (see `add_quadrotor`): named `rotor_limits`,
    one input (commands, N) and one output (thrusts, N)."""
    limits = Saturation(np.zeros(4), np.full(4, vehicle.rotor_max_thrust_n))
    tau = vehicle.motor_time_constant_s
    if tau <= 0.0:
        limits.set_name("rotor_limits")
        return limits
    b = DiagramBuilder()
    b.AddSystem(limits).set_name("limits")
    lag = b.AddSystem(FirstOrderLowPassFilter(tau, 4))
    lag.set_name("motor_lag")
    b.Connect(limits.get_output_port(), lag.get_input_port())
    b.ExportInput(limits.get_input_port(), "command")
    b.ExportOutput(lag.get_output_port(), "thrust")
    rotors = b.Build()
    rotors.set_name("rotor_limits")
    return rotors


def start_rotors(rotors, root_context, thrust_n):
    """Where a simulation's rotors start (N each; with a motor lag its state, else nothing:
    ideal rotors give what they are asked)."""
    if isinstance(rotors, Saturation):
        return
    lag = rotors.GetSubsystemByName("motor_lag")
    lag.set_initial_output_value(
        lag.GetMyMutableContextFromRoot(root_context), np.full(4, thrust_n)
    )


def _register_shape(plant, body, arm):
    """A quadrotor from primitives: a hub, two crossed arms, four rotor discs, a nose."""
    grey, dark, red = [0.3, 0.3, 0.35, 1.0], [0.1, 0.1, 0.1, 1.0], [0.9, 0.1, 0.1, 1.0]
    plant.RegisterVisualGeometry(body, RigidTransform(), Box(0.18, 0.18, 0.08), "hub", grey)
    plant.RegisterVisualGeometry(body, RigidTransform(), Box(2 * arm, 0.03, 0.02), "arm_x", dark)
    plant.RegisterVisualGeometry(body, RigidTransform(), Box(0.03, 2 * arm, 0.02), "arm_y", dark)
    for k, (x, y, _) in enumerate(_rotors(arm)):
        plant.RegisterVisualGeometry(
            body,
            RigidTransform([x, y, 0.03]),
            Cylinder(0.12, 0.01),
            f"rotor_{k}",
            [0.2, 0.4, 0.9, 0.6],
        )
    # b2 is the pointing axis: mark it with a red nose and a 1 m ray.
    plant.RegisterVisualGeometry(
        body, RigidTransform(RotationMatrix(), [0.0, 0.12, 0.0]), Sphere(0.04), "nose_b2", red
    )
    plant.RegisterVisualGeometry(
        body,
        RigidTransform(RotationMatrix.MakeXRotation(np.pi / 2), [0.0, 0.6, 0.0]),
        Cylinder(0.008, 1.0),
        "ray_b2",
        red,
    )
