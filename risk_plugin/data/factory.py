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
"""
from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from risk_plugin.config import differing_keys, to_dict
from risk_plugin.errors import FieldError, UserError
from risk_plugin.files import atomic_write_text

NET_KINDS = ("grid", "spider", "random", "junction")
JUNCTION_TYPES = ("priority", "traffic_light", "right_before_left", "allway_stop")
FACTORY_JSON = "factory.json"
SUMOCFG = "scenario.sumocfg"
SPEC_JSON = "spec.json"
TOOL_TIMEOUT_S = 300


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

    def __post_init__(self) -> None:
        def bad(name: str, problem: str) -> FieldError:
            return FieldError("FactoryConfig", name, problem)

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
    """The deterministic plan: kinds round-robin, everything else from ``(seed, index)``."""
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


def vtypes_xml(careless_share: float) -> str:
    """The drivers: ordinary Krauss drivers and a share of careless ones (see the module doc)."""
    normal = '<vType id="normal" vClass="passenger" sigma="0.5" tau="1.0" impatience="0.0"/>'
    careless = ('<vType id="careless" vClass="passenger" sigma="0.9" tau="0.4" impatience="1.0"'
                ' speedFactor="1.15" speedDev="0.1" jmIgnoreFoeProb="0.8" jmIgnoreFoeSpeed="100"'
                ' jmIgnoreJunctionFoeProb="0.8" jmDriveAfterRedTime="3" jmDriveAfterYellowTime="3"'
                ' jmTimegapMinor="0" color="1,0.3,0"/>')
    share = round(float(careless_share), 6)
    normal = normal.replace("/>", f' probability="{1 - share:g}"/>')
    careless = careless.replace("/>", f' probability="{share:g}"/>')
    return ('<additional>\n  <vTypeDistribution id="traffic">\n'
            f'    {normal}\n    {careless}\n  </vTypeDistribution>\n</additional>\n')


def sumocfg_xml(end_s: float) -> str:
    # collisions are warned and left to the recording (not teleported away); junctions checked too
    return ('<configuration>\n  <input><net-file value="net.net.xml"/>'
            '<additional-files value="vtypes.add.xml"/><route-files value="trips.rou.xml"/></input>\n'
            f'  <time><end value="{end_s:g}"/></time>\n'
            '  <processing><ignore-route-errors value="true"/><collision.action value="warn"/>'
            '<collision.check-junctions value="true"/><time-to-teleport value="60"/></processing>\n'
            '  <report><no-warnings value="true"/><no-step-log value="true"/></report>\n</configuration>\n')


def build_net(spec: NetSpec, config: FactoryConfig, out_dir: str | Path) -> Path:
    """Build one scenario into ``out_dir/<net_id>/`` (in a temporary sibling, renamed when complete);
    returns its sumocfg. SUMO's tools refusing the drawn net raise :class:`UserError`."""
    final = Path(out_dir) / spec.net_id
    work = Path(out_dir) / f".{spec.net_id}.building"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    try:
        if spec.kind == "junction":
            _single_junction(spec, work)
        else:
            _netgenerate(spec, work)
        (work / "vtypes.add.xml").write_text(vtypes_xml(config.careless_share))
        call_tool([sys.executable, str(sumo_tool("tools/randomTrips.py")), "-n", "net.net.xml", "-o", "trips.rou.xml",
                   "--period", repr(spec.period_s), "--end", repr(float(config.insert_until_s)),
                   "--seed", str(spec.seed), "--fringe-factor", "10", "--min-distance", "60",
                   "--trip-attributes", 'type="traffic" departLane="best" departSpeed="max"',
                   "--additional-files", "vtypes.add.xml", "--validate"], work, f"randomTrips.py ({spec.net_id})")
        if "<trip" not in (work / "trips.rou.xml").read_text():
            raise UserError(f"randomTrips.py ({spec.net_id}) found no routable trip")
        (work / SUMOCFG).write_text(sumocfg_xml(config.insert_until_s + 120.0))
        (work / SPEC_JSON).write_text(json.dumps(spec.to_json(), indent=2, sort_keys=True) + "\n")
        for name in ("net.net.xml", "trips.rou.xml"):  # the tools' "generated on <date>" header: same seed, same bytes
            text = (work / name).read_text()
            (work / name).write_text(re.sub(r"<!-- generated on .*?-->\n", "", text, count=1, flags=re.S))
        for p in work.iterdir():  # randomTrips' leftovers (.alt routes, plain sources) are not part of it
            if p.name not in ("net.net.xml", "vtypes.add.xml", "trips.rou.xml", SUMOCFG, SPEC_JSON):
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
        except (OSError, ValueError, KeyError):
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
