"""The README's composition example runs as written (shortened in simulated time)."""

import re
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parents[1] / "README.md"


def test_compose_example_runs():
    text = README.read_text()
    block = re.search(r"<!-- example: compose -->\s*```python\n(.*?)```", text, re.S).group(1)
    assert block.count("\n") <= 40
    namespace: dict = {}
    exec(compile(block.replace("AdvanceTo(20.0)", "AdvanceTo(3.0)"), "README", "exec"),
         namespace)
    supervisor = namespace["controller"]["supervisor"]
    status = supervisor.GetOutputPort("status").Eval(
        supervisor.GetMyContextFromRoot(namespace["simulator"].get_context()))
    assert status[0] == 0  # still drilling after 3 s
    assert namespace["diagram"].HasSubsystemNamed("image_completion")
    image = namespace["diagram"].GetSubsystemByName("image_completion")
    assert image is namespace["slow_eye"]
    # The tip is on the circle, moving round it.
    pose = namespace["station"].GetOutputPort("arm.tool_pose").Eval(
        namespace["station"].GetMyContextFromRoot(namespace["simulator"].get_context()))
    assert abs(np.hypot(*pose.translation()[:2]) - 0.004) < 2e-5
