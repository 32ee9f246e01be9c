"""``craniodrill jog``: move the drill tip in small tool-frame steps from the keyboard, to
set a trial's start as the paper's operator did with the pendant.

Keys: ``w``/``s`` +x/-x and ``a``/``d`` +y/-y of the tool frame, ``r`` up and ``f`` down
(along the tool axis; +z of ``drill_tip`` points out of the tip, so down while drilling),
``+``/``-`` double / halve the step (``hardware.jog_step_m``, 0.1 mm; 1 um to 1 mm),
``q`` quits. Each step's posture keeps the tool axis vertical and every joint inside its
limits (a step that cannot is refused with the reason); the arm is ramped there through
the command gate at ``jog_speed`` of the tip, publishing ``ARM8_COMMAND`` at the command
rate.
"""

from __future__ import annotations

import select
import sys
import termios
import time
import tty
from collections.abc import Callable

import numpy as np
from drake import lcmt_iiwa_command
from pydrake.lcm import DrakeLcmInterface

from craniodrill.diagrams.scenario import Scenario
from craniodrill.diagrams.workcell import (
    arm_joint_limits,
    make_arm_plant,
    solve_tool_posture,
    tip_pose,
)
from craniodrill.hardware.command_gate import gate_command
from craniodrill.hardware.station import ARM_COMMAND_CHANNEL, ARM_STATUS_CHANNEL

TOOL_DIRECTIONS = {
    "w": (1.0, 0.0, 0.0), "s": (-1.0, 0.0, 0.0),
    "a": (0.0, 1.0, 0.0), "d": (0.0, -1.0, 0.0),
    "r": (0.0, 0.0, -1.0), "f": (0.0, 0.0, 1.0),
}
STEP_RANGE_M = (1e-6, 1e-3)
JOG_JOINT_MARGIN = 0.02  # fraction of each joint's range kept clear


class JogError(ValueError):
    """A step that cannot be taken; the text says why."""


def jog_target(plant, q: np.ndarray, key: str, step: float) -> np.ndarray:
    """The posture one ``step`` (m) along the tool-frame direction of ``key``, tool axis
    vertical, joints ``JOG_JOINT_MARGIN`` inside their limits."""
    if key not in TOOL_DIRECTIONS:
        raise JogError(f"key '{key}' is not one of {''.join(TOOL_DIRECTIONS)}")
    X = tip_pose(plant, q)
    target = X.translation() + X.rotation().matrix() @ (step * np.asarray(TOOL_DIRECTIONS[key]))
    try:
        return solve_tool_posture(plant, target, JOG_JOINT_MARGIN, q_seed=np.asarray(q))
    except ValueError as error:
        raise JogError(f"no posture for the tip at {np.round(target * 1e3, 3)} mm: "
                       f"{str(error).splitlines()[0]}") from None


class JogSession:
    """Holds the command and ramps it to each jog target over LCM."""

    def __init__(self, scenario: Scenario, lcm: DrakeLcmInterface,
                 pump: Callable[[], None] | None = None, jog_speed: float = 0.5e-3):
        from craniodrill.diagrams.hardware_trial import wait_for_arm_status

        self._lcm, self._pump = lcm, pump
        suffix = scenario.lcm.channel_suffix
        self._command_channel = ARM_COMMAND_CHANNEL + suffix
        self._period = 1.0 / scenario.hardware.command_rate_hz
        self._plant = make_arm_plant()
        self._limits = arm_joint_limits(self._plant)
        first = wait_for_arm_status(lcm, ARM_STATUS_CHANNEL + suffix,
                                    scenario.hardware.startup_timeout_s, pump)
        self.q = np.array(first.joint_position_measured)
        self.step = float(np.clip(scenario.hardware.jog_step_m, *STEP_RANGE_M))
        self._jog_speed = jog_speed
        self._utime = int(first.utime)

    def tip(self) -> np.ndarray:
        return tip_pose(self._plant, self.q).translation()

    def press(self, key: str) -> str:
        """Acts on one key; returns a line for the operator."""
        if key in "+-":
            factor = 2.0 if key == "+" else 0.5
            self.step = float(np.clip(self.step * factor, *STEP_RANGE_M))
            return f"step {self.step * 1e6:.0f} um"
        try:
            goal = jog_target(self._plant, self.q, key, self.step)
        except JogError as error:
            return f"refused: {error}"
        self._ramp_to(goal)
        return "tip at " + ", ".join(f"{v * 1e3:.3f}" for v in self.tip()) + " mm (F_R)"

    def _ramp_to(self, goal: np.ndarray) -> None:
        # Joint speeds that move the tip at about jog_speed: the step's joint motion spread
        # over step / jog_speed seconds, never above the gate's limits.
        duration = max(self.step / self._jog_speed, self._period)
        speed = np.minimum(np.abs(goal - self.q) / duration, self._limits.velocity)
        speed = np.maximum(speed, 1e-9)
        while np.any(np.abs(goal - self.q) > 1e-12):
            self.q = gate_command(goal, self.q, self._limits.lower, self._limits.upper, speed,
                                  self._period)
            self._publish(self.q)
            self._wait()
        for _ in range(3):  # the driver keeps the last command; send it a few times
            self._publish(self.q)
            self._wait()

    def _publish(self, q: np.ndarray) -> None:
        self._utime += int(round(self._period * 1e6))
        message = lcmt_iiwa_command()
        message.utime = self._utime
        message.num_joints = len(q)
        message.joint_position = [float(v) for v in q]
        message.num_torques = 0
        message.joint_torque = []
        self._lcm.Publish(self._command_channel, message.encode())

    def _wait(self) -> None:
        if self._pump is not None:
            self._pump()
        else:
            time.sleep(self._period)
        self._lcm.HandleSubscriptions(0)


def run_jog(scenario: Scenario, lcm: DrakeLcmInterface) -> int:
    """The interactive loop on this terminal."""
    session = JogSession(scenario, lcm)
    print("jog: w/s a/d tool x/y, r/f up/down, +/- step, q quits; "
          f"step {session.step * 1e6:.0f} um", file=sys.stderr)
    stdin = sys.stdin.fileno()
    saved = termios.tcgetattr(stdin)
    try:
        tty.setcbreak(stdin)
        while True:
            ready, _, _ = select.select([sys.stdin], [], [], 0.1)
            if not ready:
                lcm.HandleSubscriptions(0)
                continue
            key = sys.stdin.read(1)
            if key == "q":
                return 0
            print(session.press(key), file=sys.stderr)
    finally:
        termios.tcsetattr(stdin, termios.TCSADRAIN, saved)
