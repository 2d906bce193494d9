"""The one place that starts SUMO: libsumo in-process by default, traci (a socket) for sumo-gui.

Everything else talks to ``session.sim`` — the libsumo module or a traci ``Connection`` — which
expose the same TraCI domains (``vehicle``, ``simulation``, ...).  Only one libsumo simulation can
live in a process, so parallelism is processes (Ray workers), never threads.
"""
from __future__ import annotations

import contextlib
import functools
import io
import os
import shutil
import sys
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from render.poses import VehicleState
from risk_plugin.errors import UserError

BACKENDS = ("libsumo", "traci")


@dataclass(frozen=True)
class SessionConfig:
    """How to start SUMO. Either ``net_file`` (plus optional route/additional files) or ``sumocfg``."""

    net_file: str | None = None
    sumocfg: str | None = None
    route_files: tuple[str, ...] = ()
    additional_files: tuple[str, ...] = ()
    step_length_s: float | None = 0.05  # None: keep the sumocfg's own step length
    seed: int = 0
    backend: str = "libsumo"
    gui: bool = False
    collision_action: str = "warn"
    collision_check_junctions: bool = True
    extra_args: tuple[str, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise UserError(f"unknown SUMO backend {self.backend!r}; choose one of {', '.join(BACKENDS)}")
        if self.gui and self.backend != "traci":
            raise UserError("--gui needs the traci backend (sumo-gui cannot run inside libsumo)")
        if (self.net_file is None) == (self.sumocfg is None):
            raise UserError("give exactly one of a .net.xml or a .sumocfg")
        if self.step_length_s is not None and not (0.0 < self.step_length_s <= 10.0):
            raise UserError(f"step length must be in (0, 10] s, got {self.step_length_s}")
        if self.collision_action not in ("none", "warn", "teleport", "remove"):
            raise UserError(f"unknown collision action {self.collision_action!r}")


def sumo_binary(*, gui: bool) -> str:
    """Path of the sumo / sumo-gui binary from the eclipse-sumo wheel (no SUMO_HOME needed)."""
    name = "sumo-gui" if gui else "sumo"
    try:
        import sumo  # the eclipse-sumo wheel

        candidate = Path(sumo.SUMO_HOME) / "bin" / name
        if candidate.exists():
            return str(candidate)
    except ImportError:
        pass
    found = shutil.which(name)
    if found is None:
        raise UserError(f"cannot find the {name} binary; install the eclipse-sumo wheel")
    return found


# SUMO reads a configuration whose root is <configuration> or, as its own examples write it,
# <sumoConfiguration>: both are SUMO configuration files.
SUMOCFG_ROOTS = ("configuration", "sumoConfiguration")


def check_xml_file(path: str | os.PathLike[str], *, kind: str, root_tag: str | tuple[str, ...] | None = None) -> Path:
    """Fail early, in one line, on a missing or malformed SUMO XML input.

    ``root_tag``: the root element it must have (one name, or a tuple of the names SUMO accepts;
    the first names the file kind in the error)."""
    p = Path(path)
    if not p.is_file():
        raise UserError(f"{kind} not found: {p}")
    try:
        root = ET.parse(p).getroot()
    except ET.ParseError as exc:
        raise UserError(f"{kind} {p} is malformed XML: {exc}") from None
    tags = (root_tag,) if isinstance(root_tag, str) else tuple(root_tag or ())
    if tags and root.tag not in tags:
        expected = " or ".join(f"<{t}>" for t in tags)
        raise UserError(f"{kind} {p} is not a SUMO {tags[0]} file (root element <{root.tag}>, expected {expected})")
    return p


@contextlib.contextmanager
def _captured_stderr() -> Iterator[Callable[[], str]]:
    """Capture file descriptor 2 (C++ SUMO writes there) while starting libsumo."""
    import tempfile

    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile(mode="w+") as tmp:
        os.dup2(tmp.fileno(), 2)

        def read() -> str:
            tmp.flush()
            tmp.seek(0)
            return tmp.read()

        try:
            yield read
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            rest = read()
            if rest and not rest.lstrip().startswith("Error"):
                sys.stderr.write(rest)  # warnings of a good start stay visible


def check_net_file(path: str | os.PathLike[str]) -> Path:
    """A readable SUMO net whose edges join existing junctions.

    SUMO itself crashes (segfault) on some broken nets — e.g. an edge whose nodes are missing —
    which no exception handler can catch inside libsumo, so such nets are refused beforehand.
    """
    p = check_xml_file(path, kind="net file", root_tag="net")
    root = ET.parse(p).getroot()
    junctions = {j.get("id") for j in root.iter("junction")}
    edges = [e for e in root.iter("edge") if e.get("function") != "internal"]
    if not edges:
        raise UserError(f"net file {p} has no edges")
    for e in edges:
        for end in ("from", "to"):
            if e.get(end) not in junctions:
                raise UserError(f"net file {p}: edge {e.get('id')!r} refers to a missing junction {e.get(end)!r}")
        if not e.findall("lane"):
            raise UserError(f"net file {p}: edge {e.get('id')!r} has no lanes")
    return p


def snapshot(sim: Any) -> list[VehicleState]:
    """Every vehicle of a running simulation (libsumo module or traci connection) as pose records."""
    v = sim.vehicle
    states = []
    for vid in v.getIDList():
        x, y = v.getPosition(vid)
        states.append(
            VehicleState(
                vehicle_id=vid,
                x_front_m=float(x),
                y_front_m=float(y),
                angle_deg=float(v.getAngle(vid)),
                length_m=float(v.getLength(vid)),
                width_m=float(v.getWidth(vid)),
                height_m=float(v.getHeight(vid)),
                speed_mps=float(v.getSpeed(vid)),
                accel_mps2=float(v.getAcceleration(vid)),
                color=tuple(int(c) for c in v.getColor(vid)),  # type: ignore[arg-type]
                type_id=str(v.getTypeID(vid)),
            )
        )
    return states


PERSON_PREFIX = "person:"  # a drawn person's id in the scene, apart from the vehicles'


def snapshot_persons(sim: Any) -> list[VehicleState]:
    """Every person of a running simulation (walking or waiting) as pose records, ids prefixed
    :data:`PERSON_PREFIX`: the cameras draw them; the radar, the contacts and the conflicts see
    vehicles only (the models were trained without persons). Persons riding in a vehicle are not
    drawn apart from it."""
    p = sim.person
    if p.getIDCount() == 0:  # the common case costs one call
        return []
    states = []
    for pid in p.getIDList():
        if p.getVehicle(pid):
            continue
        x, y = p.getPosition(pid)
        states.append(VehicleState(
            vehicle_id=PERSON_PREFIX + pid, x_front_m=float(x), y_front_m=float(y), angle_deg=float(p.getAngle(pid)),
            length_m=float(p.getLength(pid)), width_m=float(p.getWidth(pid)), height_m=float(p.getHeight(pid)),
            speed_mps=float(p.getSpeed(pid)), accel_mps2=0.0, color=tuple(int(c) for c in p.getColor(pid)),  # type: ignore[arg-type]
            type_id=str(p.getTypeID(pid))))
    return states


@functools.lru_cache(maxsize=2)
def sumo_options(binary: str) -> dict[str, tuple[str, str]]:
    """Every option ``binary`` knows (long names and synonyms) -> (its section, its type: ``FILE``,
    ``STR``, ...), from its own ``--save-template``."""
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory(prefix="risk-plugin-sumo-") as tmp:
        template = Path(tmp) / "template.xml"
        subprocess.run([binary, "--save-template", str(template)], check=True, capture_output=True, timeout=60)
        root = ET.parse(template).getroot()
    out: dict[str, tuple[str, str]] = {}
    for section in root:
        for opt in section:
            for name in [opt.tag, *(opt.get("synonymes") or "").split()]:
                out[name] = (section.tag, opt.get("type") or "STR")
    return out


def headless_sumocfg(path: str | os.PathLike[str], directory: str | os.PathLike[str]) -> tuple[Path, list[str]]:
    """``path`` as plain ``sumo`` can run it: the options it does not know (sumo-gui's own, such as
    ``osg-view``, which published scenarios carry) and those of its ``gui_only`` section (a
    ``gui-settings-file`` it would still open) dropped. Returns ``path`` itself and no names when
    there is nothing to drop; else a copy in ``directory``, its file options made absolute (SUMO reads
    them relative to the sumocfg's folder), and the names dropped."""
    src = check_xml_file(path, kind="sumocfg", root_tag=SUMOCFG_ROOTS).resolve()
    known = sumo_options(sumo_binary(gui=False))
    tree = ET.parse(src)
    root = tree.getroot()
    dropped: list[str] = []
    for parent in [root, *root]:
        for opt in list(parent):
            # a section has no value: its options are seen when it is the parent
            if opt.get("value") is None or (opt.tag in known and known[opt.tag][0] != "gui_only"):
                continue
            dropped.append(opt.tag)
            parent.remove(opt)
    if not dropped:
        return src, []
    for opt in root.iter():
        if opt.get("value") and known.get(opt.tag, ("", ""))[1] == "FILE":
            parts = [v.strip() for v in opt.get("value", "").split(",")]
            opt.set("value", ",".join(str((src.parent / v).resolve()) if v else v for v in parts))
    out = Path(directory) / src.name
    tree.write(out, encoding="utf-8", xml_declaration=True)
    return out, sorted(set(dropped))


class SumoSession:
    """A running SUMO simulation; use as a context manager so SUMO is closed on every path.

    Headless, a sumocfg whose options plain ``sumo`` does not know (sumo-gui's own) runs from a copy
    without them (:func:`headless_sumocfg`), with one warning line naming them on stderr."""

    def __init__(self, config: SessionConfig) -> None:
        self.config = config
        self.sim: Any = None
        self._headless_dir: Any = None
        self._warned = False  # the dropped options are named once per session

    # -- lifecycle ---------------------------------------------------------------------------
    def command_line(self) -> list[str]:
        c = self.config
        cmd = [sumo_binary(gui=c.gui)]
        if c.sumocfg is not None and not c.gui:
            import tempfile

            if self._headless_dir is None:
                self._headless_dir = tempfile.TemporaryDirectory(prefix="risk-plugin-sumocfg-")
            cfg, dropped = headless_sumocfg(c.sumocfg, self._headless_dir.name)
            if dropped and not self._warned:
                self._warned = True
                print(f"risk-plugin: warning: {c.sumocfg}: dropped sumo-gui's own option(s), which a "
                      f"headless run does not use or know: {', '.join(dropped)}", file=sys.stderr)
            cmd += ["-c", str(cfg)]
        elif c.sumocfg is not None:
            cmd += ["-c", str(check_xml_file(c.sumocfg, kind="sumocfg", root_tag=SUMOCFG_ROOTS))]
        else:
            cmd += ["-n", str(check_net_file(c.net_file))]
        if c.route_files:
            cmd += ["-r", ",".join(str(check_xml_file(r, kind="route file")) for r in c.route_files)]
        if c.additional_files:
            cmd += ["-a", ",".join(str(check_xml_file(a, kind="additional file")) for a in c.additional_files)]
        if c.step_length_s is not None:
            cmd += ["--step-length", repr(c.step_length_s)]
        cmd += [
            "--seed", str(int(c.seed)),
            "--collision.action", c.collision_action,
            "--collision.check-junctions", "true" if c.collision_check_junctions else "false",
            "--no-step-log", "true",
            "--no-warnings", "true",
            "--duration-log.disable", "true",
        ]
        if c.gui:
            cmd += ["--start", "--quit-on-end"]
        cmd += list(c.extra_args)
        return cmd

    def start(self) -> SumoSession:
        cmd = self.command_line()
        try:
            if self.config.backend == "libsumo":
                import libsumo

                if libsumo.isLoaded():
                    raise UserError("a libsumo simulation is already running in this process")
                with _captured_stderr() as captured:
                    try:
                        libsumo.start(cmd)
                    except Exception as exc:  # libsumo says "Process Error"; SUMO's reason went to fd 2
                        raise RuntimeError(captured() or str(exc)) from None
                self.sim = libsumo
            else:
                self.sim = self._start_traci(cmd)
        except UserError:
            raise
        except Exception as exc:  # SUMO's own refusal (bad net, bad option): one line for the user
            self.sim = None
            lines = [ln.strip() for ln in str(exc).strip().splitlines() if ln.strip()]
            errors = [ln for ln in lines if ln.startswith("Error")] or lines
            reason = errors[0] if errors else type(exc).__name__
            raise UserError(f"SUMO refused to start ({' '.join(cmd[1:3])}): {reason}") from None
        return self

    def _start_traci(self, cmd: list[str]) -> Any:
        """SUMO as a child process with a TraCI socket; its stderr is kept for the error message."""
        import subprocess
        import tempfile

        import sumolib
        import traci

        port = sumolib.miscutils.getFreeSocketPort()
        self._stderr = tempfile.TemporaryFile(mode="w+")  # noqa: SIM115 - closed in close()
        self._proc = subprocess.Popen([*cmd, "--remote-port", str(port)], stdout=subprocess.DEVNULL,
                                      stderr=self._stderr)
        try:
            # traci prints "Retrying ..." on stdout while SUMO boots: keep stdout clean for JSON.
            with contextlib.redirect_stdout(io.StringIO()):
                conn = traci.connect(port=port, proc=self._proc, waitBetweenRetries=0.02, numRetries=1500)
                conn.simulation.getDeltaT()  # SUMO accepts the socket before loading: probe it
                return conn
        except Exception as exc:
            self._proc.wait(timeout=10)
            self._stderr.seek(0)
            lines = [ln.strip() for ln in self._stderr.read().splitlines() if ln.strip()]
            errors = [ln for ln in lines if ln.startswith("Error")] or lines
            raise RuntimeError(errors[0] if errors else str(exc)) from None

    def close(self) -> None:
        try:
            self._close_sim()
        finally:
            if self._headless_dir is not None:  # the copy of the sumocfg, once SUMO is done with it
                self._headless_dir.cleanup()
                self._headless_dir = None

    def _close_sim(self) -> None:
        if self.sim is None:
            return
        sim, self.sim = self.sim, None
        try:
            sim.close()
        except Exception:  # already closed by SUMO itself (end of simulation, crash)
            pass
        proc = getattr(self, "_proc", None)
        if proc is not None:
            try:
                proc.wait(timeout=10)
            except Exception:
                proc.kill()
            self._stderr.close()

    def __enter__(self) -> SumoSession:
        if self.sim is not None:
            return self
        try:
            return self.start()
        except BaseException:
            self.close()  # nothing started: the headless copy goes too
            raise

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- stepping ----------------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        return float(self.sim.simulation.getTime())

    @property
    def step_length_s(self) -> float:
        return float(self.sim.simulation.getDeltaT())

    def step(self) -> None:
        self.sim.simulationStep()

    def snapshot(self) -> list[VehicleState]:
        """Every vehicle in the network now, as pose records (front bumper, SUMO angle)."""
        return snapshot(self.sim)

    def collisions(self) -> list[tuple[str, str]]:
        """(collider, victim) pairs SUMO detected in the last step."""
        return [(c.collider, c.victim) for c in self.sim.simulation.getCollisions()]
