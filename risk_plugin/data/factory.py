"""The net-and-demand factory: varied SUMO scenarios from a seed, made with SUMO's own tools.

Every scenario is a directory ``<out>/<net_id>/`` with ``net.net.xml``, ``vtypes.add.xml``,
``trips.rou.xml``, ``scenario.sumocfg`` and ``spec.json`` (the drawn parameters). The plan
(:func:`plan_nets`) draws every net's parameters from ``(seed, index)`` alone, so the same config
gives the same files whatever was built before; :func:`build_factory` builds what is missing and
writes ``factory.json`` (the resolved config, every net built, every net SUMO's tools rejected and
why) — a rejected net is skipped and named there, never a crash mid-corpus.

Net kinds (``kinds``):

* ``grid`` / ``spider`` / ``random``: ``netgenerate --grid|--spider|--rand`` with the drawn size;
* ``junction``: one junction of 3 or 4 arms whose neighbouring arms meet at 45°–135° (not only
  right angles), written as plain XML and built by ``netconvert``.

Every net draws its junction type (``priority``, ``traffic_light``, ``right_before_left``,
``allway_stop``), 1–3 lanes and a speed limit of 30–70 km/h. Demand is ``randomTrips.py`` (a
departure every ``period_s``, drawn per net) over a vType distribution of ordinary drivers and a
share of *careless* ones: they ignore foes with right of way (``jmIgnoreFoeProb``, at any foe speed)
and foes already in the junction (``jmIgnoreJunctionFoeProb``), drive through red
(``jmDriveAfterRedTime``), are impatient, imperfect (``sigma``) and follow closely (``tau``), so
crossings, turns, merges and rear-ends happen among normal traffic. The carelessness lives in the
scenario's own files, so ``generate``, ``run`` and a sweep on the same sumocfg see the same traffic.

**Your own net** (``net_file``, or ``osm_file`` imported with ``netconvert`` as SUMO's
``osmBuild.py`` does): every planned net is then the user's net with its own drawn demand (period,
seed) and ids ``net-0000``/``osm-0000``...; the net's own junctions, lanes and speeds stay, and the
input's SHA-256 is in each spec.json (a changed file is rebuilt). **A vehicle-class mix**
(``vehicle_mix``: shares of departures by vClass, e.g. bus 5 %, bicycle 10 %) adds one
``randomTrips.py`` trip file per class (routed for that class, SUMO's default sizes for it), and
``pedestrian_period_s`` a file of person trips; the careless share is among the passenger cars.
"""
from __future__ import annotations

import gzip
import hashlib
import json
import math
import os
import re
import shutil
import subprocess
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from risk_plugin.config import differing_keys, to_dict
from risk_plugin.errors import FieldError, UserError
from risk_plugin.files import atomic_write_text
from risk_plugin.sim.equip import SUMO_VCLASSES

NET_KINDS = ("grid", "spider", "random", "junction")
JUNCTION_TYPES = ("priority", "traffic_light", "right_before_left", "allway_stop")
FACTORY_JSON = "factory.json"
SUMOCFG = "scenario.sumocfg"
SPEC_JSON = "spec.json"
TOOL_TIMEOUT_S = 300
# the road vClasses a demand mix may add beside passenger cars (each routed for its own class)
MIX_VCLASSES = ("bus", "coach", "truck", "trailer", "delivery", "taxi", "emergency", "motorcycle", "moped", "bicycle")
# how a user's OSM file becomes a net: SUMO's osmBuild.py defaults, with sidewalks and crossings guessed
OSM_TYPEMAPS = ("osmNetconvert.typ.xml", "osmNetconvertUrbanDe.typ.xml", "osmNetconvertPedestrians.typ.xml",
                "osmNetconvertBicycle.typ.xml")
OSM_NETCONVERT_OPTIONS = ("--geometry.remove", "--ramps.guess", "--junctions.join", "--tls.guess-signals",
                          "--tls.discard-simple", "--tls.join", "--sidewalks.guess", "--crossings.guess",
                          "--roundabouts.guess", "--no-turnarounds", "true")


def parse_vehicle_mix(text: str) -> tuple[tuple[str, float], ...]:
    """``"bus:0.05,bicycle:0.1"`` as ``(("bus", 0.05), ("bicycle", 0.1))``; one line naming a bad item."""
    out = []
    for item in (t.strip() for t in text.split(",") if t.strip()):
        vclass, sep, share = item.partition(":")
        try:
            out.append((vclass.strip(), float(share)))
        except ValueError:
            raise UserError(f"--vehicle-mix item {item!r} is not CLASS:SHARE (e.g. bus:0.05)") from None
        if not sep:
            raise UserError(f"--vehicle-mix item {item!r} is not CLASS:SHARE (e.g. bus:0.05)")
    return tuple(out)


def file_sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def sumo_tool(name: str) -> Path:
    """A binary or tool script of the installed SUMO (``bin/netgenerate``, ``tools/randomTrips.py``)."""
    import sumo

    return Path(sumo.SUMO_HOME) / name


def call_tool(cmd: list[str], cwd: Path, what: str) -> None:
    """Run one of SUMO's tools; its refusal becomes one line naming the tool and SUMO's reason."""
    try:
        env = {**os.environ, "SUMO_HOME": str(sumo_tool(""))}  # the tools look their XML schemas up there
        done = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=TOOL_TIMEOUT_S, env=env)
    except subprocess.TimeoutExpired:
        raise UserError(f"{what} ran past {TOOL_TIMEOUT_S} s") from None
    if done.returncode != 0:
        lines = [ln.strip() for ln in (done.stderr + done.stdout).splitlines() if ln.strip()]
        reason = next((ln for ln in lines if "rror" in ln), lines[-1] if lines else f"exit {done.returncode}")
        raise UserError(f"{what} failed: {reason}")


@dataclass(frozen=True, kw_only=True)
class FactoryConfig:
    """What the factory makes; every range is ``(low, high)`` and drawn per net."""

    nets: int = 24
    seed: int = 0
    kinds: tuple[str, ...] = NET_KINDS
    junction_types: tuple[str, ...] = JUNCTION_TYPES
    insert_until_s: float = 300.0  # randomTrips' --end: departures stop here
    period_s: tuple[float, float] = (0.8, 2.5)  # one departure every period_s (drawn per net)
    speed_kmh: tuple[float, float] = (30.0, 70.0)
    lanes: tuple[int, int] = (1, 3)
    careless_share: float = 0.25  # share of drivers of the careless vType
    careless_style: str = "ignore_foes"  # how they are careless: one of CARELESS_STYLES, or several comma-joined
    net_file: str | None = None  # the user's .net.xml(.gz): demand over it instead of generated nets
    osm_file: str | None = None  # the user's OpenStreetMap extract, imported with netconvert
    vehicle_mix: tuple[tuple[str, float], ...] = ()  # (vClass, share of departures) beside passenger cars
    pedestrian_period_s: float | None = None  # a person trip every this many seconds (None: no persons)
    # added after factories, datasets and models were saved: left out of to_dict at their defaults
    ADDED_AT_DEFAULT: ClassVar[tuple[str, ...]] = ("net_file", "osm_file", "vehicle_mix", "pedestrian_period_s",
                                                  "careless_style")

    @property
    def user_net(self) -> str | None:
        """The user's net or OSM file (None: generated nets)."""
        return self.net_file or self.osm_file

    def __post_init__(self) -> None:
        def bad(name: str, problem: str, also: tuple[str, ...] = ()) -> FieldError:
            return FieldError("FactoryConfig", name, problem, also)

        if not (isinstance(self.nets, int) and 1 <= self.nets <= 10_000):
            raise bad("nets", f"must be an integer in [1, 10000], got {self.nets}")
        if not (isinstance(self.seed, int) and self.seed >= 0):
            raise bad("seed", f"must be an integer >= 0, got {self.seed}")
        for name, allowed in (("kinds", NET_KINDS), ("junction_types", JUNCTION_TYPES)):
            value = tuple(getattr(self, name))
            object.__setattr__(self, name, value)
            unknown = [v for v in value if v not in allowed]
            if unknown or not value:
                raise bad(name, f"has unknown {name.replace('_', ' ')} {unknown or '(none)'}; "
                                f"choose from {', '.join(allowed)}")
            if len(set(value)) != len(value):
                raise bad(name, f"names {value} with a repeat")
        for name, lo_min, hi_max in (("period_s", 0.05, 60.0), ("speed_kmh", 10.0, 150.0), ("lanes", 1, 4)):
            value = tuple(getattr(self, name))
            object.__setattr__(self, name, value)
            if len(value) != 2 or not all(isinstance(v, int | float) and math.isfinite(v) for v in value) \
                    or not (lo_min <= value[0] <= value[1] <= hi_max):
                raise bad(name, f"must be (low, high) within [{lo_min}, {hi_max}], got {value}")
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in self.lanes):
            raise bad("lanes", f"must be whole numbers of lanes, got {self.lanes}")
        if not (math.isfinite(self.insert_until_s) and 10 <= self.insert_until_s <= 86_400):
            raise bad("insert_until_s", f"must be within [10, 86400] s, got {self.insert_until_s}")
        if not (isinstance(self.careless_share, int | float) and 0.0 <= self.careless_share <= 1.0):
            raise bad("careless_share", f"must be within [0, 1], got {self.careless_share}")
        styles = careless_styles(self.careless_style) if isinstance(self.careless_style, str) else ()
        if not styles or any(s not in CARELESS_STYLES for s in styles) or len(set(styles)) != len(styles):
            raise bad("careless_style", f"must be one or more of {', '.join(CARELESS_STYLES)} (comma-joined, "
                                        f"each once), got {self.careless_style!r}")
        object.__setattr__(self, "careless_style", ",".join(styles))
        if self.net_file and self.osm_file:
            raise bad("net_file", "and {osm_file} exclude each other: give one net", also=("osm_file",))
        for name in ("net_file", "osm_file"):
            value = getattr(self, name)
            if value is not None:
                path = Path(value)
                if not path.is_file():
                    raise bad(name, f"{value} not found")
                object.__setattr__(self, name, str(path.resolve()))
        try:
            mix = tuple((str(c), float(v)) for c, v in self.vehicle_mix)
        except (TypeError, ValueError):
            raise bad("vehicle_mix", f"must be (vClass, share) pairs, got {self.vehicle_mix!r}") from None
        object.__setattr__(self, "vehicle_mix", mix)
        unknown = [c for c, _ in mix if c not in MIX_VCLASSES]
        if unknown:
            known = [c for c in unknown if c in SUMO_VCLASSES]
            raise bad("vehicle_mix", f"has {'unknown ' if len(known) < len(unknown) else ''}vClass(es) "
                                     f"{', '.join(map(repr, unknown))}; a mix takes {', '.join(MIX_VCLASSES)} "
                                     "(passenger cars are the rest)")
        if len({c for c, _ in mix}) != len(mix):
            raise bad("vehicle_mix", f"names a vClass twice: {mix}")
        if any(not (math.isfinite(v) and 0.0 < v < 1.0) for _, v in mix) or sum(v for _, v in mix) >= 1.0:
            raise bad("vehicle_mix", f"shares must be in (0, 1) and leave passenger cars a share, got {mix}")
        if self.pedestrian_period_s is not None and not (isinstance(self.pedestrian_period_s, int | float)
                                                         and math.isfinite(self.pedestrian_period_s)
                                                         and 0.05 <= self.pedestrian_period_s <= 3600):
            raise bad("pedestrian_period_s", f"must be within [0.05, 3600] s, got {self.pedestrian_period_s}")


@dataclass(frozen=True)
class NetSpec:
    """One planned scenario: everything drawn for it (saved as spec.json)."""

    net_id: str
    index: int
    kind: str
    junction_type: str
    lanes: int
    speed_mps: float
    period_s: float
    seed: int
    shape: dict[str, Any]  # kind-specific: grid size, spider arms, arm angles, ...

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def _junction_angles(rng: np.random.Generator, arms: int) -> list[float]:
    """Arm directions (degrees) whose neighbours are 45°–135° apart (3 arms: the widest gap may reach 180°)."""
    top = 135.0 if arms == 4 else 180.0
    for _ in range(1000):
        gaps = rng.uniform(45.0, top, size=arms - 1)
        last = 360.0 - gaps.sum()
        if 45.0 <= last <= top:
            start = rng.uniform(0.0, 360.0)
            return [round(float((start + s) % 360.0), 3) for s in np.concatenate([[0.0], np.cumsum(gaps)])]
    raise AssertionError("no arm angles found")  # cannot happen for 3 or 4 arms


def grows_only_nets(old: dict[str, Any], new: dict[str, Any]) -> bool:
    """Whether factory config ``new`` (a ``to_dict``) is ``old`` with more nets: then every net of
    ``old`` is a net of ``new``, the same bytes (:func:`plan_nets` draws net i from ``(seed, i)``), and
    a factory or dataset built with ``old`` can be extended in place."""
    return {**old, "nets": new.get("nets")} == new and int(new["nets"]) > int(old.get("nets", 0))


def plan_nets(config: FactoryConfig) -> list[NetSpec]:
    """The deterministic plan: kinds round-robin, everything else from ``(seed, index)``; over a
    user's net, its demand only (period, seed)."""
    if config.user_net:
        return _plan_user_nets(config)
    out = []
    for i in range(config.nets):
        kind = config.kinds[i % len(config.kinds)]
        rng = np.random.default_rng(np.random.SeedSequence(config.seed, spawn_key=(i,)))
        jtype = str(rng.choice(config.junction_types))
        lanes = int(rng.integers(config.lanes[0], config.lanes[1] + 1))
        speed = float(rng.uniform(*config.speed_kmh)) / 3.6
        period = float(rng.uniform(*config.period_s))
        if kind == "grid":
            shape: dict[str, Any] = {"number": int(rng.integers(2, 5)), "length_m": round(float(rng.uniform(80, 200)), 1)}
        elif kind == "spider":
            shape = {"arms": int(rng.integers(3, 7)), "circles": int(rng.integers(1, 4)),
                     "radius_m": round(float(rng.uniform(60, 140)), 1)}
        elif kind == "random":
            shape = {"iterations": int(rng.integers(15, 50)), "min_distance_m": round(float(rng.uniform(60, 100)), 1),
                     "max_distance_m": round(float(rng.uniform(150, 250)), 1)}
        else:
            arms = int(rng.choice([3, 4]))
            shape = {"angles_deg": _junction_angles(rng, arms), "arm_m": round(float(rng.uniform(150, 250)), 1)}
        out.append(NetSpec(net_id=f"{kind}-{i:04d}", index=i, kind=kind, junction_type=jtype, lanes=lanes,
                           speed_mps=round(speed, 3), period_s=round(period, 3),
                           seed=int(rng.integers(0, 2**31 - 1)), shape=shape))
    return out


def _plan_user_nets(config: FactoryConfig) -> list[NetSpec]:
    kind = "osm" if config.osm_file else "net"
    source = str(config.user_net)
    digest = file_sha256(source)
    out = []
    for i in range(config.nets):
        rng = np.random.default_rng(np.random.SeedSequence(config.seed, spawn_key=(i,)))
        period = float(rng.uniform(*config.period_s))
        out.append(NetSpec(net_id=f"{kind}-{i:04d}", index=i, kind=kind, junction_type="the net's own", lanes=0,
                           speed_mps=0.0, period_s=round(period, 3), seed=int(rng.integers(0, 2**31 - 1)),
                           shape={"source": source, "sha256": digest}))
    return out


def _user_net(spec: NetSpec, where: Path) -> None:
    """The user's net as ``net.net.xml``: an OSM file through netconvert, a net copied (unzipped)."""
    source = Path(spec.shape["source"])
    if spec.kind == "osm":
        typemaps = ",".join(str(sumo_tool(f"data/typemap/{t}")) for t in OSM_TYPEMAPS)
        call_tool([str(sumo_tool("bin/netconvert")), "--osm-files", str(source), "--type-files", typemaps,
                   *OSM_NETCONVERT_OPTIONS, "-o", "net.net.xml"], where, f"netconvert ({source.name})")
        return
    data = source.read_bytes()
    if data[:2] == b"\x1f\x8b":
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError) as exc:
            raise UserError(f"{source} is not a readable gzip file: {exc}") from None
    (where / "net.net.xml").write_bytes(data)
    from risk_plugin.sim.session import check_net_file

    try:
        check_net_file(where / "net.net.xml")
    except UserError as exc:  # name the user's file, not our copy of it
        raise UserError(str(exc).replace(str(where / "net.net.xml"), str(source))) from None


def _netgenerate(spec: NetSpec, where: Path) -> None:
    s = spec.shape
    common = ["--default.lanenumber", str(spec.lanes), "--default.speed", repr(spec.speed_mps),
              "--default-junction-type", spec.junction_type, "--seed", str(spec.seed),
              "--no-turnarounds", "true", "-o", "net.net.xml"]
    if spec.kind == "grid":
        kind = ["--grid", "--grid.number", str(s["number"]), "--grid.length", repr(s["length_m"]),
                "--grid.attach-length", repr(s["length_m"])]
    elif spec.kind == "spider":
        kind = ["--spider", "--spider.arm-number", str(s["arms"]), "--spider.circle-number", str(s["circles"]),
                "--spider.space-radius", repr(s["radius_m"]), "--spider.omit-center", "false"]
    else:
        kind = ["--rand", "--rand.iterations", str(s["iterations"]), "--rand.min-distance", repr(s["min_distance_m"]),
                "--rand.max-distance", repr(s["max_distance_m"]), "--rand.min-angle", "45",
                "--rand.bidi-probability", "1"]
    call_tool([str(sumo_tool("bin/netgenerate")), *kind, *common], where, f"netgenerate ({spec.net_id})")


def _single_junction(spec: NetSpec, where: Path) -> None:
    s = spec.shape
    nodes = [f'  <node id="C" x="0" y="0" type="{spec.junction_type}"/>']
    edges = []
    for k, a in enumerate(s["angles_deg"]):
        x, y = s["arm_m"] * math.cos(math.radians(a)), s["arm_m"] * math.sin(math.radians(a))
        nodes.append(f'  <node id="A{k}" x="{x:.2f}" y="{y:.2f}" type="priority"/>')
        for eid, fr, to in ((f"in{k}", f"A{k}", "C"), (f"out{k}", "C", f"A{k}")):
            edges.append(f'  <edge id="{eid}" from="{fr}" to="{to}" numLanes="{spec.lanes}" speed="{spec.speed_mps}"'
                         f' priority="{2 if k % 2 == 0 else 1}"/>')
    (where / "junction.nod.xml").write_text("<nodes>\n" + "\n".join(nodes) + "\n</nodes>\n")
    (where / "junction.edg.xml").write_text("<edges>\n" + "\n".join(edges) + "\n</edges>\n")
    call_tool([str(sumo_tool("bin/netconvert")), "--node-files", "junction.nod.xml", "--edge-files",
               "junction.edg.xml", "--no-turnarounds", "true", "-o", "net.net.xml"], where,
              f"netconvert ({spec.net_id})")


# How the careless drivers are careless. ``ignore_foes`` (what the training factory makes): they ignore
# foes with right of way at any speed, drive through red, are impatient and follow closely.
# ``tailgate``: they keep every right of way but follow at a quarter-second headway and half a metre,
# speed 30 % over the limit, dawdle hard (sigma 1) and change lanes assertively into small gaps: the
# rear-end and side-swipe contacts that the junction's foes do not make (the uncertainty evaluation
# of the shipped model held it out; a corpus may mix both, ``ignore_foes,tailgate``).
CARELESS_STYLES = {
    "ignore_foes": ('sigma="0.9" tau="0.4" impatience="1.0" speedFactor="1.15" speedDev="0.1" jmIgnoreFoeProb="0.8"'
                    ' jmIgnoreFoeSpeed="100" jmIgnoreJunctionFoeProb="0.8" jmDriveAfterRedTime="3"'
                    ' jmDriveAfterYellowTime="3" jmTimegapMinor="0"'),
    "tailgate": ('sigma="1.0" tau="0.25" minGap="0.5" accel="3.5" decel="6" speedFactor="1.3" speedDev="0.1"'
                 ' impatience="0.5" lcAssertive="5" lcCooperative="0" lcSpeedGain="5" lcImpatience="1"'),
}


def careless_styles(style: str) -> tuple[str, ...]:
    """The styles a ``careless_style`` names (``"ignore_foes,tailgate"`` -> both), in its order."""
    return tuple(s.strip() for s in style.split(",") if s.strip())


def careless_vtype_id(style: str, styles: tuple[str, ...]) -> str:
    """A careless vType's id: ``careless`` when one style is drawn (the id every older net and corpus
    holds), ``careless_<style>`` when several share the careless drivers."""
    return "careless" if len(styles) == 1 else f"careless_{style}"


def vtypes_xml(careless_share: float, mix: tuple[tuple[str, float], ...] = (), style: str = "ignore_foes") -> str:
    """The drivers: ordinary Krauss drivers and a share of careless ones (see the module doc and
    :data:`CARELESS_STYLES`; several styles split the share evenly); one vType per class of the mix
    (SUMO's default size and dynamics for that vClass)."""
    styles = careless_styles(style)
    share = round(float(careless_share), 6)
    each = round(share / len(styles), 6)
    lines = [f'<vType id="normal" vClass="passenger" sigma="0.5" tau="1.0" impatience="0.0" probability="{1 - share:g}"/>']
    lines += [f'<vType id="{careless_vtype_id(s, styles)}" vClass="passenger" {CARELESS_STYLES[s]} color="1,0.3,0"'
              f' probability="{each:g}"/>' for s in styles]
    classes = "".join(f'  <vType id="{c}" vClass="{c}" sigma="0.5"/>\n' for c, _ in mix)
    body = "".join(f"    {line}\n" for line in lines)
    return f'<additional>\n  <vTypeDistribution id="traffic">\n{body}  </vTypeDistribution>\n{classes}</additional>\n'


def sumocfg_xml(end_s: float, route_files: tuple[str, ...] = ("trips.rou.xml",)) -> str:
    # collisions are warned and left to the recording (not teleported away); junctions checked too
    return ('<configuration>\n  <input><net-file value="net.net.xml"/>'
            f'<additional-files value="vtypes.add.xml"/><route-files value="{",".join(route_files)}"/></input>\n'
            f'  <time><end value="{end_s:g}"/></time>\n'
            '  <processing><ignore-route-errors value="true"/><collision.action value="warn"/>'
            '<collision.check-junctions value="true"/><time-to-teleport value="60"/></processing>\n'
            '  <report><no-warnings value="true"/><no-step-log value="true"/></report>\n</configuration>\n')


def demand_files(config: FactoryConfig) -> tuple[str, ...]:
    """The route files of every net of ``config``: passenger trips, one per mixed class, persons."""
    return ("trips.rou.xml", *(f"trips_{c}.rou.xml" for c, _ in config.vehicle_mix),
            *(("persons.rou.xml",) if config.pedestrian_period_s else ()))


def _random_trips(spec: NetSpec, config: FactoryConfig, work: Path) -> None:
    """randomTrips.py once per demand file: passenger cars (normal and careless), each mixed vClass
    at its share of the departures, persons walking."""
    tool = [sys.executable, str(sumo_tool("tools/randomTrips.py")), "-n", "net.net.xml",
            "--end", repr(float(config.insert_until_s)), "--fringe-factor", "10", "--min-distance", "60",
            "--additional-files", "vtypes.add.xml", "--validate"]
    passenger_share = 1.0 - sum(v for _, v in config.vehicle_mix)
    runs = [("trips.rou.xml", "traffic", spec.period_s / passenger_share, spec.seed, [])]
    runs += [(f"trips_{c}.rou.xml", c, spec.period_s / share, (spec.seed + 1 + k) % (2**31 - 1),
              ["--vclass", c, "--prefix", f"{c}_"]) for k, (c, share) in enumerate(config.vehicle_mix)]
    for name, vtype, period, seed, extra in runs:
        call_tool([*tool, "-o", name, "--period", repr(round(period, 6) if extra else period), "--seed", str(seed),
                   "--trip-attributes", f'type="{vtype}" departLane="best" departSpeed="max"', *extra],
                  work, f"randomTrips.py ({spec.net_id}{', ' + vtype if extra else ''})")
        if "<trip" not in (work / name).read_text():
            raise UserError(f"randomTrips.py ({spec.net_id}) found no routable trip"
                            + (f" for vClass {vtype}" if extra else ""))
    if config.pedestrian_period_s:
        call_tool([*tool, "-o", "persons.rou.xml", "--period", repr(float(config.pedestrian_period_s)),
                   "--seed", str((spec.seed + 101) % (2**31 - 1)), "--pedestrians", "--prefix", "ped_",
                   "--max-distance", "1500"], work, f"randomTrips.py ({spec.net_id}, persons)")
        if "<person" not in (work / "persons.rou.xml").read_text():
            raise UserError(f"randomTrips.py ({spec.net_id}) found no walkable person trip")


def build_net(spec: NetSpec, config: FactoryConfig, out_dir: str | Path) -> Path:
    """Build one scenario into ``out_dir/<net_id>/`` (in a temporary sibling, renamed when complete);
    returns its sumocfg. SUMO's tools refusing the drawn net raise :class:`UserError`."""
    final = Path(out_dir) / spec.net_id
    work = Path(out_dir) / f".{spec.net_id}.building"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    routes = demand_files(config)
    try:
        if spec.kind in ("net", "osm"):
            _user_net(spec, work)
        elif spec.kind == "junction":
            _single_junction(spec, work)
        else:
            _netgenerate(spec, work)
        (work / "vtypes.add.xml").write_text(vtypes_xml(config.careless_share, config.vehicle_mix, config.careless_style))
        _random_trips(spec, config, work)
        (work / SUMOCFG).write_text(sumocfg_xml(config.insert_until_s + 120.0, routes))
        (work / SPEC_JSON).write_text(json.dumps(spec.to_json(), indent=2, sort_keys=True) + "\n")
        # the tools' "generated on <date>" header: same seed, same bytes (a user's net is kept as given)
        for name in (*(("net.net.xml",) if spec.kind != "net" else ()), *routes):
            text = (work / name).read_text()
            (work / name).write_text(re.sub(r"<!-- generated on .*?-->\n", "", text, count=1, flags=re.S))
        for p in work.iterdir():  # randomTrips' leftovers (.alt routes, plain sources) are not part of it
            if p.name not in ("net.net.xml", "vtypes.add.xml", *routes, SUMOCFG, SPEC_JSON):
                p.unlink()
        shutil.rmtree(final, ignore_errors=True)
        work.rename(final)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    return final / SUMOCFG


def _built(spec: NetSpec, out: Path) -> bool:
    try:
        return json.loads((out / spec.net_id / SPEC_JSON).read_text()) == spec.to_json() \
            and (out / spec.net_id / SUMOCFG).is_file()
    except (OSError, ValueError):
        return False


@dataclass
class FactoryResult:
    out_dir: Path
    built: list[str]
    rejected: dict[str, str]

    def sumocfgs(self) -> list[Path]:
        return [self.out_dir / n / SUMOCFG for n in self.built]


def build_factory(out_dir: str | Path, config: FactoryConfig, *, log: Any = None) -> FactoryResult:
    """Build every planned net not already built (resumable: a net whose spec.json matches is kept);
    nets SUMO's tools reject are skipped and named in ``factory.json``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    saved = out / FACTORY_JSON
    if saved.is_file():
        try:
            old = json.loads(saved.read_text())["config"]
        except (OSError, ValueError, KeyError, TypeError):
            raise UserError(f"{saved} is not a factory.json this tool wrote") from None
        new = to_dict(config)
        if old != new:
            if not grows_only_nets(old, new):
                raise UserError(f"{out} holds a factory built with another config (differs in "
                                f"{', '.join(differing_keys(old, new))}); use another directory")
            if log:
                log(f"factory: extending {out} from {old['nets']} to {config.nets} nets (the plan's first "
                    f"{old['nets']} are the same nets)")
    built, rejected = [], {}
    for spec in plan_nets(config):
        if not _built(spec, out):
            try:
                build_net(spec, config, out)
            except UserError as exc:
                if config.user_net and not built:  # the user's own net: its first failure is theirs to see
                    raise
                rejected[spec.net_id] = str(exc)
                if log:
                    log(f"factory: skipped {spec.net_id}: {exc}")
                continue
        built.append(spec.net_id)
    atomic_write_text(saved, json.dumps({"config": to_dict(config), "built": built, "rejected": rejected,
                                         "kinds": {n: n.split("-")[0] for n in built}}, indent=2) + "\n")
    return FactoryResult(out_dir=out, built=built, rejected=rejected)


def read_factory(out_dir: str | Path) -> FactoryResult:
    p = Path(out_dir) / FACTORY_JSON
    try:
        doc = json.loads(p.read_text())
        return FactoryResult(out_dir=Path(out_dir), built=list(doc["built"]), rejected=dict(doc["rejected"]))
    except FileNotFoundError:
        raise UserError(f"{p} not found: build the factory first (risk-plugin factory {out_dir})") from None
    except (OSError, ValueError, KeyError) as exc:
        raise UserError(f"{p} is not a readable factory.json: {exc}") from None
