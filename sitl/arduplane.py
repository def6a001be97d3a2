"""Launcher for real ArduPilot SITL (ArduPlane), built-in plane physics or JSBSim (Rascal).

Nothing of ArduPilot lives in this repository: point ``--ardupilot PATH`` (a
checkout, or the binary itself) or ``$ARDUPILOT_HOME`` at a tree where
``./waf configure --board sitl && ./waf plane`` has been run.

* ``model="plane"``: ArduPilot's built-in fixed-wing physics, parameters from
  ``Tools/autotest/models/plane.parm``;
* ``model="jsbsim"``: the Rascal 110 in JSBSim (``Tools/autotest/aircraft/Rascal``),
  parameters from ``Tools/autotest/default_params/plane-jsbsim.parm``.  ArduPilot
  runs an executable named ``JSBSim``; a wrapper around :mod:`sitl.jsbsim_shim`
  is written into the run directory and put first on ArduPilot's PATH.

Instance ``N`` (``-I N``) shifts every port by 10 N: SERIAL0 on TCP 5760 + 10 N
(SITL waits there for its first client before it runs), SERIAL1 / SERIAL2 on
5762 + 10 N / 5763 + 10 N.  The process runs in its own session (so its whole
group can be stopped), its output goes to a log file in the run directory,
and ``eeprom.bin`` (parameters, mission) stays there between runs.
"""

from __future__ import annotations

import asyncio
import math
import os
import signal
import subprocess
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from sitl.jsbsim_shim import write_wrapper

BINARY_REL = Path("build/sitl/bin/arduplane")
PLANE_PARM_REL = Path("Tools/autotest/models/plane.parm")
JSBSIM_PARM_REL = Path("Tools/autotest/default_params/plane-jsbsim.parm")
AUTOTEST_REL = Path("Tools/autotest")
MODELS = ("plane", "jsbsim")


class ArduPilotNotFound(FileNotFoundError):
    """No ArduPlane SITL binary where it was looked for."""


def find_arduplane_binary(ardupilot: str | os.PathLike | None = None,
                          env: Mapping[str, str] | None = None) -> Path | None:
    """The arduplane SITL binary: from ``ardupilot`` (a checkout or the binary), else ``$ARDUPILOT_HOME``; None if absent."""
    env = os.environ if env is None else env
    candidates = []
    if ardupilot:
        p = Path(ardupilot).expanduser()
        candidates += [p] if p.is_file() else [p / BINARY_REL]
    elif env.get("ARDUPILOT_HOME"):
        candidates.append(Path(env["ARDUPILOT_HOME"]).expanduser() / BINARY_REL)
    for c in candidates:
        if c.is_file() and os.access(c, os.X_OK):
            return c.resolve()
    return None


def ardupilot_root(binary: Path) -> Path:
    """The checkout a binary at ``<root>/build/sitl/bin/arduplane`` belongs to."""
    b = binary.resolve()
    return b.parents[3] if len(b.parents) > 3 and b.parent.name == "bin" else b.parent


@dataclass(frozen=True)
class SitlPorts:
    serial0: int  # TCP; SITL waits for the first client here
    serial1: int
    serial2: int

    @classmethod
    def for_instance(cls, instance: int) -> "SitlPorts":
        base = 5760 + 10 * int(instance)
        return cls(base, base + 2, base + 3)


def home_string(lat_deg: float, lon_deg: float, alt_amsl_m: float, heading_deg: float) -> str:
    return f"{lat_deg:.7f},{lon_deg:.7f},{alt_amsl_m:.2f},{heading_deg % 360.0:.1f}"


def scenario_home(scenario) -> str:
    """--home from a Scenario: home, on the runway the simulator and the emulator take off along
    (:func:`sitl.truth.runway_heading_rad`, away from the fence's centroid).  (It used to face the
    entry, north where the entry is overhead: on dtu-paper that climb-out runs through building 0,
    which the daemon's take-off check refuses.)"""
    from sitl.truth import runway_heading_rad

    hdg = math.degrees(math.pi / 2.0 - runway_heading_rad(scenario))
    return home_string(scenario.home_lat_deg, scenario.home_lon_deg, scenario.home_alt_amsl_m, hdg)


class ArduPlaneSitl:
    """Real ArduPlane SITL as an async context manager.

    ``async with ArduPlaneSitl(scenario, model="jsbsim") as sitl:`` then connect
    to ``sitl.url`` (``tcp:127.0.0.1:5760`` for instance 0).
    """

    def __init__(
        self,
        scenario=None,
        *,
        home: str | None = None,
        ardupilot: str | os.PathLike | None = None,
        binary: str | os.PathLike | None = None,
        model: str = "plane",
        instance: int = 0,
        speedup: float = 1.0,
        workdir: str | os.PathLike | None = None,
        wipe: bool = False,
        extra_args: Sequence[str] = (),
        env: Mapping[str, str] | None = None,
    ):
        if model not in MODELS:
            raise ValueError(f"model must be one of {MODELS}, got {model!r}")
        if instance < 0:
            raise ValueError("instance must be >= 0")
        self.binary = Path(binary) if binary is not None else find_arduplane_binary(ardupilot, env)
        if self.binary is None:
            raise ArduPilotNotFound(
                "no ArduPlane SITL binary: pass --ardupilot PATH or set ARDUPILOT_HOME to a checkout with "
                f"{BINARY_REL} (./waf configure --board sitl && ./waf plane)")
        self.root = ardupilot_root(self.binary)
        if home is None:
            if scenario is None:
                raise ValueError("need a scenario or home='lat,lon,alt,heading'")
            home = scenario_home(scenario)
        self.home = home
        self.model = model
        self.instance = int(instance)
        self.speedup = float(speedup)
        self.ports = SitlPorts.for_instance(self.instance)
        self._own_workdir = workdir is None
        self.workdir = Path(workdir) if workdir is not None else Path(tempfile.mkdtemp(prefix=f"arduplane-I{instance}-"))
        self.wipe = wipe
        self.extra_args = list(extra_args)
        self.base_env = dict(os.environ if env is None else env)
        self.log_path = self.workdir / "arduplane.log"
        self.proc: subprocess.Popen | None = None
        self._log = None

    @property
    def url(self) -> str:
        """pymavlink URL of SERIAL0."""
        return f"tcp:127.0.0.1:{self.ports.serial0}"

    @property
    def mavsdk_url(self) -> str:
        return f"tcpout://127.0.0.1:{self.ports.serial0}"

    def defaults_files(self) -> list[Path]:
        rel = PLANE_PARM_REL if self.model == "plane" else JSBSIM_PARM_REL
        return [self.root / rel]

    def command(self) -> list[str]:
        """The ArduPilot command line (what sim_vehicle.py would run)."""
        model = "plane" if self.model == "plane" else "jsbsim"
        cmd = [
            str(self.binary),
            "--model", model,
            "--speedup", f"{self.speedup:g}",
            "--slave", "0",
            "--defaults", ",".join(str(p) for p in self.defaults_files()),
            "--sim-address=127.0.0.1",
            f"-I{self.instance}",
            "--home", self.home,
        ]
        if self.model == "jsbsim":
            cmd += ["--autotest-dir", str(self.root / AUTOTEST_REL)]
        if self.wipe:
            cmd.append("--wipe")
        return cmd + self.extra_args

    def environment(self) -> dict[str, str]:
        env = dict(self.base_env)
        if self.model == "jsbsim":
            shim_dir = self.workdir / "bin"
            write_wrapper(shim_dir)
            env["PATH"] = os.pathsep.join([str(shim_dir), env.get("PATH", "")])
        return env

    def start(self) -> None:
        if self.proc is not None:
            raise RuntimeError("already started")
        missing = [p for p in self.defaults_files() if not p.is_file()]
        if missing and self.root.joinpath("Tools").is_dir():
            raise ArduPilotNotFound(f"parameter file not found: {missing[0]}")
        self.workdir.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(self.command(), cwd=self.workdir, env=self.environment(),
                                     stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT,
                                     start_new_session=True)

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """SIGTERM to SITL's own process group (JSBSim included), SIGKILL after ``timeout_s``; returns the exit status."""
        p = self.proc
        if p is None:
            return None
        try:
            if p.poll() is None:
                self._signal_group(signal.SIGTERM)
                try:
                    p.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    self._signal_group(signal.SIGKILL)
                    p.wait(timeout_s)
            return p.returncode
        finally:
            self._signal_group(signal.SIGKILL)  # leftovers of the session (a JSBSim child), if any
            if self._log is not None:
                self._log.close()
                self._log = None

    def _signal_group(self, sig) -> None:
        try:
            os.killpg(self.proc.pid, sig)  # the group we created with start_new_session
        except (ProcessLookupError, PermissionError):
            pass

    def log_text(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    async def wait_listening(self, timeout_s: float = 30.0) -> None:
        """Until SITL reports that SERIAL0 waits for its client (read from the log, so the port is left for the client)."""
        loop = asyncio.get_running_loop()
        t_end = loop.time() + timeout_s
        while loop.time() < t_end:
            if self.proc is not None and self.proc.poll() is not None:
                raise RuntimeError(f"arduplane exited with {self.proc.returncode}; log:\n{self.log_text()[-2000:]}")
            if "Waiting for connection" in self.log_text() or "bind port" in self.log_text():
                return
            await asyncio.sleep(0.1)
        raise TimeoutError(f"arduplane not listening on {self.ports.serial0} after {timeout_s} s")

    async def __aenter__(self) -> "ArduPlaneSitl":
        await asyncio.to_thread(self.start)
        return self

    async def __aexit__(self, *exc) -> None:
        await asyncio.to_thread(self.stop)
