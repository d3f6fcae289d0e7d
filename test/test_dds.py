"""The middleware settings of rpp_msgs_py.dds: the environment the project's processes
get, and the Fast DDS profile doing what its comment says (Linux: counted in /proc)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sensor_msgs.msg import JointState

from rpp_msgs_py import dds, topics

#: Publishes SAMPLES reliable JointStates at about 2 kHz once a reader matched, and prints
#: how often its own Fast DDS event thread ("dds.ev.0") was woken meanwhile.
PUBLISHER = """
import json, pathlib, sys, time
import rclpy
from sensor_msgs.msg import JointState
from rpp_msgs_py import topics

def event_thread_wakeups():
    for task in pathlib.Path("/proc/self/task").iterdir():
        if (task / "comm").read_text().strip() == "dds.ev.0":
            status = (task / "status").read_text().splitlines()
            return int(next(l for l in status if l.startswith("voluntary_ctxt_switches")).split()[1])
    raise SystemExit("no dds.ev.0 thread")

rclpy.init()
node = rclpy.create_node("profile_probe_publisher")
pub = topics.stream_publisher(node, JointState, "/profile_probe")
deadline = time.monotonic() + 30
while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
    time.sleep(0.01)
time.sleep(0.3)
before = event_thread_wakeups()
for k in range(int(sys.argv[1])):
    pub.publish(JointState(name=["a"], effort=[float(k)]))
    time.sleep(0.0005)
print(json.dumps({"wakeups": event_thread_wakeups() - before}), flush=True)
time.sleep(0.5)
"""
SAMPLES = 400


def test_localhost_env_and_configure_middleware_keep_what_the_user_set(monkeypatch):
    monkeypatch.delenv(dds.PROFILES_VARIABLE, raising=False)
    env = dds.localhost_env(42, base={"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET", "ROS_STATIC_PEERS": "10.0.0.2"})
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST" and env["ROS_DOMAIN_ID"] == "42"
    assert "ROS_STATIC_PEERS" not in env
    assert Path(env[dds.PROFILES_VARIABLE]) == dds.FASTDDS_PROFILES and dds.FASTDDS_PROFILES.is_file()
    assert dds.localhost_env(42, base={dds.PROFILES_VARIABLE: "mine.xml"})[dds.PROFILES_VARIABLE] == "mine.xml"
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "SUBNET")
    monkeypatch.setenv(dds.PROFILES_VARIABLE, "mine.xml")
    dds.configure_middleware()
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET" and os.environ[dds.PROFILES_VARIABLE] == "mine.xml"


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="counts threads' wake-ups in /proc (Linux)")
def test_fastdds_profile_spares_the_writer_a_wakeup_per_sample(ros_context):
    """Without the profile Fast DDS wakes the writer's event thread at least once per
    reliable sample (nack suppression timer at 0 s); with it, the timer is re-armed at
    most 200 times a second (here: about 1000 against 170 wake-ups for 400 samples)."""
    context, domain_id = ros_context
    import rclpy

    node = rclpy.create_node("profile_probe_reader", context=context)
    received: list[float] = []
    topics.stream_subscription(node, JointState, "/profile_probe", lambda m: received.append(m.effort[0]))
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executor.add_node(node)
    wakeups = {}
    try:
        for profile in (True, False):
            env = dds.localhost_env(domain_id)
            if not profile:
                env.pop(dds.PROFILES_VARIABLE)
            received.clear()
            proc = subprocess.Popen([sys.executable, "-c", PUBLISHER, str(SAMPLES)], env=env, stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True)
            deadline = time.monotonic() + 60
            while proc.poll() is None and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.01)
            out, err = proc.communicate(timeout=10)
            assert proc.returncode == 0, err
            assert "XMLPARSER" not in err, err            # Fast DDS accepted the profile
            assert len(received) == SAMPLES                # reliable: every sample arrived either way
            wakeups[profile] = json.loads(out.strip().splitlines()[-1])["wakeups"]
    finally:
        executor.shutdown(timeout_sec=0)
        node.destroy_node()
    assert wakeups[False] >= 0.8 * SAMPLES, wakeups
    assert wakeups[True] <= wakeups[False] / 4, wakeups
