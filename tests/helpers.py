"""Helpers shared by test modules: the in-process CLI runner, a tiny SUMO net, a toy window dataset.

Imported as ``from tests.helpers import ...`` (pytest's importlib mode makes ``tests`` a namespace
package rooted here, so no ``sys.path`` edits are needed). Fixtures stay in ``conftest.py``; this
file holds plain objects a test module imports by name.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

# A model small enough to train in a second on 32x32 images (CLI tests of train/cv/experiment).
TINY_MODEL_TOML = """
[model]
stem_stride = 8
stem_channels = 4
filters = 4
lstm_hidden = 8
head_hidden = 8

[train]
epochs = 1
batch_size = 32
"""


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    """The CLI in-process (no interpreter start-up per call): exit code, stdout, stderr."""
    import contextlib
    import io

    from risk_plugin.cli.main import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(argv)
        except SystemExit as exc:  # argparse errors
            rc = int(exc.code or 0)
    return rc, out.getvalue(), err.getvalue()


def one_line_error(rc: int, err: str) -> str:
    """Assert the bad-input contract (exit 2, one line naming the problem) and return the line."""
    lines = [line for line in err.splitlines() if line.strip()]
    assert rc == 2, err
    assert len(lines) == 1 and lines[0].startswith("risk-plugin"), err
    return lines[0]


class SyntheticWindows(Dataset):
    """Separable toy windows with the WindowDataset item contract (see ``risk_plugin.learn.train``).

    Each episode shows a bright square on a dark, noisy background in every camera. In collision
    episodes it moves towards the image centre and arrives there at the event; otherwise it moves
    along the border. Windows are the last ``windows_per_episode`` 5-frame windows before the event
    (``time_to_event_s`` counts down to 0 at ``step_s`` per window). Deterministic in ``seed``.
    """

    def __init__(self, *, episodes: int = 16, windows_per_episode: int = 6, cameras: int = 1,
                 image_size: int = 32, seq_len: int = 5, state_dim: int = 3, action_dim: int = 2,
                 step_s: float = 0.05, seed: int = 0):
        rng = np.random.default_rng(seed)
        s, frames = image_size, windows_per_episode + seq_len - 1
        self.seq_len = seq_len
        items = []
        for e in range(episodes):
            collide = e % 2 == 0
            eid = f"syn{seed}-{e:03d}"
            side = rng.uniform(0, 2 * np.pi)
            speed = rng.uniform(0.8, 1.2)
            video = rng.integers(0, 40, size=(cameras, frames, 3, s, s), dtype=np.uint8)
            centres = []
            for f in range(frames):
                left = (frames - 1 - f) / max(frames - 1, 1)  # 1 at the first frame, 0 at the event
                if collide:
                    r = 0.42 * s * left * speed
                    ang = side
                else:
                    r = 0.42 * s
                    ang = side + (1 - left) * 1.2 * speed
                centres.append((s / 2 + r * np.cos(ang), s / 2 + r * np.sin(ang)))
            half = max(1, s // 12)
            for f, (cx, cy) in enumerate(centres):
                x0, y0 = int(round(cx)) - half, int(round(cy)) - half
                video[:, f, :, max(y0, 0):max(y0 + 2 * half, 0), max(x0, 0):max(x0 + 2 * half, 0)] = 230
            state = rng.normal(0, 1, size=(frames, state_dim)).astype(np.float32) * 2 + 10
            action = rng.normal(0, 1, size=(frames, action_dim)).astype(np.float32)
            for w in range(windows_per_episode):
                sl = slice(w, w + seq_len)
                items.append({
                    "images": torch.from_numpy(np.ascontiguousarray(video[:, sl])),
                    "state": torch.from_numpy(state[sl].copy()),
                    "action": torch.from_numpy(action[sl].copy()),
                    "label": torch.tensor(1.0 if collide else 0.0),
                    "time_to_event_s": torch.tensor((windows_per_episode - 1 - w) * step_s, dtype=torch.float32),
                    "episode_id": eid,
                })
        self.items = items
        self.episode_ids = [it["episode_id"] for it in items]
        self.labels = np.array([float(it["label"]) for it in items])

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict[str, Any]:
        return self.items[i]


def build_tiny_net(directory: Path, *, step_length_s: float = 0.05, flows: str | None = None) -> Path:
    """A T-junction the project has never seen (skewed arms, two lanes on the main road) and a
    .sumocfg with a little traffic; returns the .sumocfg path."""
    import subprocess

    from risk_plugin.sim.session import sumo_binary

    directory.mkdir(parents=True, exist_ok=True)
    (directory / "t.nod.xml").write_text(
        '<nodes><node id="a" x="0" y="0"/><node id="j" x="80" y="10" type="priority"/>'
        '<node id="b" x="170" y="0"/><node id="c" x="95" y="-90"/></nodes>')
    (directory / "t.edg.xml").write_text(
        '<edges><edge id="aj" from="a" to="j" numLanes="2" speed="13.9"/><edge id="ja" from="j" to="a" numLanes="2" speed="13.9"/>'
        '<edge id="jb" from="j" to="b" numLanes="2" speed="13.9"/><edge id="bj" from="b" to="j" numLanes="2" speed="13.9"/>'
        '<edge id="cj" from="c" to="j" numLanes="1" speed="10"/><edge id="jc" from="j" to="c" numLanes="1" speed="10"/></edges>')
    netconvert = Path(sumo_binary(gui=False)).with_name("netconvert")
    subprocess.run([str(netconvert), "-n", "t.nod.xml", "-e", "t.edg.xml", "-o", "t.net.xml", "--no-turnarounds"],
                   cwd=directory, check=True, capture_output=True)
    flows = flows or (
        '<flow id="ab" begin="0" end="600" period="4" from="aj" to="jb" departSpeed="max"/>'
        '<flow id="ba" begin="1" end="600" period="5" from="bj" to="ja" departSpeed="max"/>'
        '<flow id="cb" begin="2" end="600" period="7" from="cj" to="jb" departSpeed="max"/>')
    (directory / "t.rou.xml").write_text(f"<routes>{flows}</routes>")
    (directory / "t.sumocfg").write_text(
        '<configuration><input><net-file value="t.net.xml"/><route-files value="t.rou.xml"/></input>'
        f'<time><step-length value="{step_length_s}"/></time></configuration>')
    return directory / "t.sumocfg"


# A careless driver (m, ignoring the priority road) hits p in the junction of build_tiny_net's
# T-junction at t = 4.3 s; q drives by. The sweep and report tests work their numbers out from it.
COLLIDING_FLOWS = ('<vType id="careless" jmIgnoreFoeProb="1" jmIgnoreFoeSpeed="100" jmIgnoreJunctionFoeProb="1" '
                   'speedDev="0" impatience="1"/><vType id="car" speedDev="0"/>'
                   '<vehicle id="p" type="car" depart="0" departPos="30" departSpeed="max"><route edges="aj jb"/></vehicle>'
                   '<vehicle id="m" type="careless" depart="0" departPos="60" departSpeed="max"><route edges="cj jb"/></vehicle>'
                   '<vehicle id="q" type="car" depart="0" departPos="5" departSpeed="max"><route edges="bj ja"/></vehicle>')
