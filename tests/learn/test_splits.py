"""The split of a grown corpus (``splits.grow_split``) and the ``split.json`` every training writes:
an earlier training's episodes keep their side, only new episodes are drawn, and ``train --init M
--split-from M`` on a corpus grown with ``generate --resume`` never validates on an episode M was
fitted to."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from risk_plugin.errors import UserError
from risk_plugin.learn.splits import SPLIT_FILE, Split, grow_split, hold_out_episodes, read_split
from tests.helpers import TINY_MODEL_TOML, one_line_error, run_cli


def windows(episodes: dict[str, int]) -> tuple[list[str], list[float]]:
    """Per-window episode ids and online labels: 3 windows an episode, the last one positive when
    the episode collides (``episodes[e] == 1``)."""
    ids, labels = [], []
    for e, collided in episodes.items():
        ids += [e] * 3
        labels += [0.0, 0.0, float(collided)]
    return ids, labels


def test_grown_corpus_keeps_the_old_sides_and_draws_only_the_new_episodes() -> None:
    base = Split(training=("a", "b", "c", "d"), validation=("e",))
    # a..e were there before; f..o are new: 6 calm, 4 collided
    episodes = {e: 0 for e in "abcde"} | {e: 0 for e in "fghijk"} | {e: 1 for e in "lmno"}
    ids, labels = windows(episodes)
    tr, va = grow_split(ids, 0.5, seed=3, base=base, labels=labels)
    train_eps, val_eps = {ids[i] for i in tr}, {ids[i] for i in va}
    assert train_eps.isdisjoint(val_eps) and train_eps | val_eps == set(episodes)
    assert set("abcd") <= train_eps and "e" in val_eps
    # the new episodes are drawn exactly as hold_out_episodes draws them alone: half of each class
    new = [i for i, e in enumerate(ids) if e in "fghijklmno"]
    _, new_va = hold_out_episodes([ids[i] for i in new], 0.5, seed=3, labels=[labels[i] for i in new])
    assert val_eps - {"e"} == {ids[new[j]] for j in new_va}
    assert len(val_eps & set("fghijk")) == 3 and len(val_eps & set("lmno")) == 2
    # every window of an episode is on its episode's side
    assert sorted(np.concatenate([tr, va]).tolist()) == list(range(len(ids)))


def test_no_new_episode_gives_the_base_split_and_one_new_episode_trains() -> None:
    base = Split(training=("a", "b"), validation=("c",))
    ids, labels = windows({"a": 0, "b": 1, "c": 0})
    tr, va = grow_split(ids, 0.1, seed=0, base=base, labels=labels)
    assert {ids[i] for i in va} == {"c"} and {ids[i] for i in tr} == {"a", "b"}
    ids, labels = windows({"a": 0, "b": 1, "c": 0, "d": 1})
    tr, va = grow_split(ids, 0.5, seed=0, base=base, labels=labels)
    assert {ids[i] for i in va} == {"c"} and "d" in {ids[i] for i in tr}


def test_a_split_of_another_corpus_is_refused() -> None:
    base = Split(training=("a", "b", "x"), validation=("y",))
    ids, labels = windows({"a": 0, "b": 1, "c": 0})
    with pytest.raises(UserError, match=r"2 of its 4 episodes are not in this dataset \(e.g. 'x'\)"):
        grow_split(ids, 0.1, seed=0, base=base, labels=labels)
    with pytest.raises(UserError, match="both training and validation, e.g. 'b'"):
        Split(training=("a", "b"), validation=("b",))


def test_the_split_file_is_the_one_that_travels_with_a_model() -> None:
    from risk_plugin.model import checkpoint

    assert SPLIT_FILE == checkpoint.SPLIT  # calibrate (which may not import learn) copies checkpoint.SPLIT


def test_read_split_refuses_what_is_not_a_split(tmp_path: Path) -> None:
    good = Split(training=("a",), validation=("b",))
    (tmp_path / SPLIT_FILE).write_text(json.dumps(good.to_dict(seed=0)))
    assert read_split(tmp_path) == good == read_split(tmp_path / SPLIT_FILE)
    cases = {"missing": None, "torn": '{"format": "risk-plugin-split", "trai',
             "foreign": json.dumps({"format": "other", "training": [], "validation": []}),
             "not lists": json.dumps({"format": "risk-plugin-split", "training": "a", "validation": []}),
             "overlap": json.dumps({"format": "risk-plugin-split", "training": ["a"], "validation": ["a"]})}
    expect = {"missing": "no split.json there", "torn": "not readable JSON", "foreign": "not a risk-plugin-split",
              "not lists": "must be lists of episode ids", "overlap": "both training and validation"}
    for name, text in cases.items():
        d = tmp_path / name.replace(" ", "_")
        d.mkdir()
        if text is not None:
            (d / SPLIT_FILE).write_text(text)
        with pytest.raises(UserError, match=expect[name]):
            read_split(d)


@pytest.mark.usefixtures("one_torch_thread")
def test_train_writes_its_split_and_continues_another(tmp_path: Path) -> None:
    """Real episodes, real training. ``train`` writes ``split.json`` (and counts in model.json);
    ``--init M --split-from M`` on M's corpus repeats M's split exactly; a split of an older, smaller
    corpus (here: M's, less three of its training episodes) keeps its sides and draws only the
    episodes it does not name."""
    from risk_plugin.data.generate import GenerateConfig, generate
    from risk_plugin.model import checkpoint
    from risk_plugin.sim.frames import RecordConfig

    data = tmp_path / "data"
    generate(GenerateConfig(episodes=8, seed=5, record=RecordConfig(cameras=("left",), image_size=32)), out=data,
             workers=1, progress=False)
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY_MODEL_TOML)

    def train(out: Path, *extra: str) -> dict:
        rc, _, err = run_cli(["train", "--data", str(data), "--out", str(out), "--cameras", "left", "--stride", "8",
                              "--config", str(cfg), "--val-fraction", "0.25", "--labels", "online",
                              "--mc-samples", "2", "--no-progress", "--seed", "1", *extra])
        assert rc == 0, err
        return json.loads((out / SPLIT_FILE).read_text())

    # saved to be served "head": --init continues it as the "gal" training it was (mc_scope is no weight)
    first = train(tmp_path / "m1", "--serve-mc-scope", "head")
    assert first["split_from"] is None and len(first["training"]) + len(first["validation"]) == 8
    assert len(first["validation"]) == 2 and set(first["training"]).isdisjoint(first["validation"])
    meta = checkpoint.read_meta(tmp_path / "m1")
    assert meta["split"]["validation_episodes"] == 2 == meta["dataset"]["val_episodes"]
    assert meta["split"]["training_episodes"] == 6 == meta["dataset"]["train_episodes"]

    again = train(tmp_path / "m2", "--init", str(tmp_path / "m1"), "--split-from", str(tmp_path / "m1"))
    assert (again["training"], again["validation"]) == (first["training"], first["validation"])
    assert again["split_from"] == str(tmp_path / "m1")  # as given, like the command: no machine's absolute path
    assert checkpoint.read_meta(tmp_path / "m2")["init_from"]["dir"] == str(tmp_path / "m1")

    older = tmp_path / "older"
    older.mkdir()
    kept = first["training"][3:]
    (older / SPLIT_FILE).write_text(json.dumps(Split(tuple(kept), tuple(first["validation"])).to_dict()))
    grown = train(tmp_path / "m3", "--split-from", str(older))
    assert set(kept) <= set(grown["training"]) and set(first["validation"]) <= set(grown["validation"])
    assert len(grown["validation"]) == 3  # the 3 episodes the older split lacks: one of them drawn (0.25 of 3 -> 1)
    assert checkpoint.read_meta(tmp_path / "m3")["split"]["from"] == str(older)
    assert f"The split continues `{older}`'s" in (tmp_path / "m3" / checkpoint.CARD).read_text()
    assert "The split continues" not in (tmp_path / "m1" / checkpoint.CARD).read_text()

    # a split that names episodes this corpus lacks: one line, exit 2, no model written
    other = tmp_path / "other"
    other.mkdir()
    (other / SPLIT_FILE).write_text(json.dumps(Split(("nope-000001",), ()).to_dict()))
    rc, _, err = run_cli(["train", "--data", str(data), "--out", str(tmp_path / "m4"), "--cameras", "left",
                          "--config", str(cfg), "--no-progress", "--split-from", str(other)])
    assert "not in this dataset" in one_line_error(rc, err)
    assert not (tmp_path / "m4" / checkpoint.META).exists()
