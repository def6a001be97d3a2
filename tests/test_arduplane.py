"""sitl.arduplane (real ArduPilot SITL launcher) and the JSBSim shim; the real-SITL test needs a binary."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from sitl import jsbsim_shim
from sitl.arduplane import (
    ArduPilotNotFound,
    ArduPlaneSitl,
    SitlPorts,
    find_arduplane_binary,
    scenario_home,
)
from tests.conftest_emulator import emu_scenario  # noqa: F401

REPO = Path(__file__).resolve().parents[1]


def _fake_tree(root: Path, script: str = "#!/bin/sh\nexit 0\n") -> Path:
    b = root / "build/sitl/bin/arduplane"
    b.parent.mkdir(parents=True)
    b.write_text(script)
    b.chmod(0o755)
    for rel in ("Tools/autotest/models/plane.parm", "Tools/autotest/default_params/plane-jsbsim.parm"):
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text("")
    return b


def test_find_binary(tmp_path):
    assert find_arduplane_binary(env={}) is None
    b = _fake_tree(tmp_path / "ap")
    assert find_arduplane_binary(env={"ARDUPILOT_HOME": str(tmp_path / "ap")}) == b.resolve()
    assert find_arduplane_binary(tmp_path / "ap", env={}) == b.resolve()
    assert find_arduplane_binary(b, env={}) == b.resolve()
    # --ardupilot wins over ARDUPILOT_HOME, even when it points nowhere.
    assert find_arduplane_binary(tmp_path / "nothing", env={"ARDUPILOT_HOME": str(tmp_path / "ap")}) is None
    with pytest.raises(ArduPilotNotFound, match="ARDUPILOT_HOME"):
        ArduPlaneSitl(home="1,2,3,4", env={})


def test_command_lines(tmp_path, emu_scenario):
    b = _fake_tree(tmp_path / "ap")
    s = ArduPlaneSitl(emu_scenario, binary=b, model="plane", instance=2, workdir=tmp_path / "run")
    cmd = s.command()
    assert cmd[0] == str(b) and cmd[cmd.index("--model") + 1] == "plane" and "-I2" in cmd
    assert cmd[cmd.index("--defaults") + 1].endswith("Tools/autotest/models/plane.parm")
    lat, lon, alt, hdg = map(float, cmd[cmd.index("--home") + 1].split(","))
    assert (lat, lon) == pytest.approx((emu_scenario.home_lat_deg, emu_scenario.home_lon_deg), abs=1e-7)
    assert alt == pytest.approx(emu_scenario.home_alt_amsl_m, abs=0.01) and 0 <= hdg < 360
    assert s.ports == SitlPorts(5780, 5782, 5783) and s.url == "tcp:127.0.0.1:5780"
    j = ArduPlaneSitl(emu_scenario, binary=b, model="jsbsim", workdir=tmp_path / "run2")
    cmd = j.command()
    assert cmd[cmd.index("--model") + 1] == "jsbsim"
    assert cmd[cmd.index("--defaults") + 1].endswith("Tools/autotest/default_params/plane-jsbsim.parm")
    assert cmd[cmd.index("--autotest-dir") + 1].endswith("Tools/autotest")
    assert scenario_home(emu_scenario) == cmd[cmd.index("--home") + 1]
    # Real SITL takes off on the simulator's and the emulator's runway, whose climb-out is clear.
    import math

    from autonomy.takeoff import check_climb_out
    from autonomy.world import World
    from sitl.truth import runway_heading_rad

    assert hdg == pytest.approx(math.degrees(math.pi / 2 - runway_heading_rad(emu_scenario)) % 360.0, abs=0.05)
    check_climb_out(emu_scenario, World.known_from(emu_scenario), math.pi / 2 - math.radians(hdg))
    with pytest.raises(ValueError):
        ArduPlaneSitl(emu_scenario, binary=b, model="gazebo")


async def test_launch_session_log_path_and_stop(tmp_path, emu_scenario):
    # A stand-in binary: logs its arguments and which JSBSim it would run, then waits to be stopped.
    script = textwrap.dedent("""\
        #!/bin/sh
        echo "args: $*"
        echo "jsbsim: $(command -v JSBSim)"
        echo "Waiting for connection ...."
        trap 'echo got TERM; exit 0' TERM
        while true; do sleep 0.05; done
        """)
    b = _fake_tree(tmp_path / "ap", script)
    sitl = ArduPlaneSitl(emu_scenario, binary=b, model="jsbsim", workdir=tmp_path / "run")
    async with sitl:
        await asyncio.wait_for(sitl.wait_listening(5.0), 10.0)
        assert os.getsid(sitl.proc.pid) == sitl.proc.pid  # its own session
        pid = sitl.proc.pid
    assert sitl.proc.returncode == 0
    log = sitl.log_text()
    assert "--model jsbsim" in log and "got TERM" in log
    assert f"jsbsim: {tmp_path / 'run' / 'bin' / 'JSBSim'}" in log  # the shim comes first on PATH
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)


def test_shim_filters_nice():
    assert jsbsim_shim.filter_args(["--nice=0.00000001", "--suspend", "--script=a.xml"]) == ["--suspend",
                                                                                              "--script=a.xml"]
    assert jsbsim_shim.filter_args(["--nice", "0.1", "--realtime"]) == ["--realtime"]
    assert jsbsim_shim.filter_args(["--nice", "--realtime"]) == ["--realtime"]


def _run_wrapper(tmp_path, args, target):
    exe = jsbsim_shim.write_wrapper(tmp_path / "bin")
    env = dict(os.environ)
    if target is None:
        env.pop(jsbsim_shim.TARGET_ENV, None)
        env["PATH"] = f"{tmp_path / 'bin'}{os.pathsep}/usr/bin:/bin"
    else:
        env[jsbsim_shim.TARGET_ENV] = target
    return subprocess.run([str(exe), *args], env=env, capture_output=True, text=True, timeout=30)


def test_shim_forwards_to_target(tmp_path):
    fake = tmp_path / "fake_jsbsim.py"
    fake.write_text("import sys\nprint('ARGS', sys.argv[1:])\nsys.exit(3)\n")
    r = _run_wrapper(tmp_path, ["--nice=0.00000001", "--suspend", "--simulation-rate=1000",
                                "--logdirectivefile=fgout.xml", "--script=jsbsim_start.xml"],
                     f"{sys.executable} {fake}")
    assert r.returncode == 3, r.stderr
    assert "ARGS ['--suspend', '--simulation-rate=1000', '--logdirectivefile=fgout.xml', '--script=jsbsim_start.xml']" \
        in r.stdout


def test_shim_without_jsbsim_says_so(tmp_path):
    if jsbsim_shim._entry_point() is not None:
        pytest.skip("the jsbsim package is installed here")
    r = _run_wrapper(tmp_path, ["--nice=0.00000001"], None)
    assert r.returncode == jsbsim_shim.EXIT_NO_JSBSIM
    assert "pip install jsbsim" in r.stderr


_BINARY = find_arduplane_binary()


@pytest.mark.arduplane
@pytest.mark.skipif(_BINARY is None, reason="no ArduPlane SITL binary: set ARDUPILOT_HOME to an ArduPilot checkout "
                                              "built with ./waf configure --board sitl && ./waf plane")
async def test_real_arduplane_heartbeat(tmp_path, emu_scenario):
    from pymavlink import mavutil

    async with ArduPlaneSitl(emu_scenario, model="plane", instance=7, workdir=tmp_path, wipe=True) as sitl:
        await asyncio.wait_for(sitl.wait_listening(30.0), 40.0)

        def hb():
            c = mavutil.mavlink_connection(sitl.url, source_system=255)
            try:
                return c.wait_heartbeat(timeout=30)
            finally:
                c.close()

        m = await asyncio.wait_for(asyncio.to_thread(hb), 60.0)
        assert m is not None and m.type == 1 and m.autopilot == 3
