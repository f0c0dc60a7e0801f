"""The re-planner's Drake systems (paper Sec. 2.3.3): `Replanner`, a thin wrapper round
planning.replanner's pure `step` with its state in the Context, behind a C++ `PortSwitch`
(`add_replanner`), and the paper's ideal range sensor (`RangeSensor`).
"""

from __future__ import annotations

from pydrake.common.value import AbstractValue
from pydrake.systems.framework import EventStatus, LeafSystem
from pydrake.systems.primitives import PortSwitch

from drake_gnc.planning.replanner import (
    Mode,
    PlannerState,
    ReplannerSetup,
    Sensed,
    initial_state,
    reference_at,
    step,
)
from drake_gnc.signals import PLANT_STATE, REFERENCE, REPLANNER_STATUS
from drake_gnc.world.obstacles import cylinder_distance


class Replanner(LeafSystem):
    """The re-planner (Sec. 2.3.3) between the global reference and the controller.

    Inputs: `sensed` (abstract `Sensed`): the obstacles known and the distances to them;
    `global_reference` (signals.REFERENCE): the global trajectory (m, s, map frame).
    Outputs: `reference` (signals.REFERENCE): the reference the controller tracks, the
    global one passed through while nothing is in the way; `status`
    (signals.REPLANNER_STATUS); `route` (abstract, InputPortIndex, a C++ state port): which
    input of the `PortSwitch` that `add_replanner` puts behind it carries the reference now,
    `route_ports` = (global, replanned), so that while watching the controller reads the
    global reference from C++ and this system's Python output is not evaluated at all.

    Its `PlannerState` is the Context's abstract state, updated every `setup.period_s` (a
    whole number of control ticks, on their instants) by `step`: the diagram can run several
    simulations, and a cloned Context continues as the original would. The route is the
    state's mode, kept beside it where C++ reads it."""

    def __init__(self, setup: ReplannerSetup, route_ports):
        super().__init__()
        self.set_name("replanner")
        self.setup, self.route_ports = setup, tuple(route_ports)
        self._sensed = self.DeclareAbstractInputPort("sensed", AbstractValue.Make(Sensed((), ())))
        self._global = self.DeclareVectorInputPort("global_reference", REFERENCE.size)
        self._state = self.DeclareAbstractState(AbstractValue.Make(initial_state(setup)))
        self._route = self.DeclareAbstractState(AbstractValue.Make(self.route_ports[0]))
        self.DeclarePeriodicUnrestrictedUpdateEvent(setup.period_s, 0.0, self._update)
        state_ticket = self.abstract_state_ticket(self._state)
        self.DeclareVectorOutputPort(
            "reference",
            REFERENCE.size,
            self._reference,
            prerequisites_of_calc={
                self.time_ticket(),
                state_ticket,
                self.input_port_ticket(self._global.get_index()),
            },
        )
        self.DeclareVectorOutputPort(
            "status",
            REPLANNER_STATUS.size,
            lambda context, out: out.SetFromVector(self._get(context).status()),
            prerequisites_of_calc={state_ticket},
        )
        self.DeclareStateOutputPort("route", self._route)

    def planner_state(self, root_context) -> PlannerState:
        """The state in a simulation's root context."""
        return self._get(self.GetMyContextFromRoot(root_context))

    def _get(self, context):
        return context.get_abstract_state(self._state).get_value()

    def _update(self, context, state):
        old = self._get(context)
        new = step(self.setup, old, self._sensed.Eval(context), context.get_time())
        if new is old:  # watching, nothing in the way: Drake need not copy the state back
            return EventStatus.DidNothing()
        state.get_mutable_abstract_state(self._state).set_value(new)
        route = self.route_ports[0 if new.mode == Mode.IDLE else 1]
        state.get_mutable_abstract_state(self._route).set_value(route)
        return EventStatus.Succeeded()

    def _reference(self, context, out):
        s = self._get(context)
        if s.mode == Mode.IDLE:  # the global reference, bit for bit
            out.SetFromVector(self._global.Eval(context))
        else:
            out.SetFromVector(reference_at(self.setup, s, context.get_time()))


def add_replanner(builder, setup: ReplannerSetup, global_reference):
    """Add the re-planner to a DiagramBuilder behind a C++ `PortSwitch` ("tracked_reference")
    between the global reference (the output port `global_reference`) and the re-planner's
    own. Returns (replanner, the switch's output port: the reference the controller tracks)."""
    switch = builder.AddSystem(PortSwitch(REFERENCE.size))
    switch.set_name("tracked_reference")
    through, replanned = switch.DeclareInputPort("global"), switch.DeclareInputPort("replanned")
    planner = builder.AddSystem(Replanner(setup, (through.get_index(), replanned.get_index())))
    builder.Connect(global_reference, through)
    builder.Connect(global_reference, planner.GetInputPort("global_reference"))
    builder.Connect(planner.GetOutputPort("reference"), replanned)
    builder.Connect(planner.GetOutputPort("route"), switch.get_port_selector_input_port())
    return planner, switch.get_output_port()


class RangeSensor(LeafSystem):
    """The paper's ideal range sensor: the true obstacles and the distance from the
    vehicle's centre to each one's surface, computed when read (the re-planner samples them).

    Input `plant_state` (signals.PLANT_STATE). Output `sensed` (abstract `Sensed`; m).
    perception.Perception takes its place in the realistic model."""

    def __init__(self, obstacles):
        super().__init__()
        self.set_name("range_sensor")
        self.obstacles = tuple(obstacles)
        self._state = self.DeclareVectorInputPort("plant_state", PLANT_STATE.size)
        # Only the plant's state: no other change has to reach it.
        self.DeclareAbstractOutputPort(
            "sensed",
            lambda: AbstractValue.Make(Sensed((), ())),
            self._sensed,
            prerequisites_of_calc={self.input_port_ticket(self._state.get_index())},
        )

    def _sensed(self, context, out):
        p = self._state.Eval(context)[PLANT_STATE.position].tolist()
        ranges = tuple(cylinder_distance(p, c)[0] for c in self.obstacles)
        out.set_value(Sensed(self.obstacles, ranges))
