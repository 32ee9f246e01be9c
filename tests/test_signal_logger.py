"""The run's LCM log: standard format, flushed as it goes, readable by lcm.EventLog."""

import lcm
import numpy as np
from drake import lcmt_drake_signal
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from craniodrill.hardware.lcm_log import LcmLogWriter
from craniodrill.systems.signal_logger import PoseToVector, SignalLogger, signal_channel


def test_logger_writes_readable_flushed_lcm_log(tmp_path):
    path = tmp_path / "run.lcm"
    writer = LcmLogWriter(path)
    builder = DiagramBuilder()
    source = builder.AddSystem(ConstantVectorSource([1.0, 2.0, 3.0]))
    logger = builder.AddSystem(SignalLogger(writer, {"q": 3}, rate_hz=10.0))
    builder.Connect(source.get_output_port(), logger.GetInputPort("q"))
    simulator = Simulator(builder.Build())
    simulator.AdvanceTo(0.45)
    size_before_close = path.stat().st_size
    assert size_before_close > 0  # flushed while the run goes on
    writer.close()
    log = lcm.EventLog(str(path), "r")
    events = list(iter(log.read_next_event, None))
    assert [e.channel for e in events] == [signal_channel("q")] * 5  # t = 0, 0.1, ... 0.4
    message = lcmt_drake_signal.decode(events[-1].data)
    assert message.val == (1.0, 2.0, 3.0) and message.timestamp == 400_000


def test_pose_to_vector_angle():
    system = PoseToVector()
    context = system.CreateDefaultContext()
    X = RigidTransform(RollPitchYaw(np.pi + 0.01, 0, 0), [1, 2, 3])  # tool axis 0.01 off down
    system.get_input_port().FixValue(context, X)
    out = system.get_output_port().Eval(context)
    np.testing.assert_allclose(out, [1, 2, 3, 0.01], atol=1e-12)
