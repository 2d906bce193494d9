"""Resumable training: an interrupted and resumed run gives the uninterrupted run's model bit for bit
(also through early stopping); a state of another run or a torn file is refused; ``risk-plugin
train`` refuses a leftover state without --resume and removes it once the model is saved."""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch

import risk_plugin.learn.train as train_mod
from risk_plugin.errors import UserError
from risk_plugin.learn.train import RESUME_FILE, TrainConfig, train
from risk_plugin.model.dpm import ModelConfig
from tests.helpers import TINY_MODEL_TOML, SyntheticWindows, one_line_error, run_cli

MODEL = ModelConfig(cameras=("dash",), image_size=32, state_dim=3, action_dim=2, stem_channels=4,
                    stem_stride=8, filters=4, lstm_hidden=6, head_hidden=8)
NO_VAL = TrainConfig(epochs=3, batch_size=8, lr=1e-2, val_fraction=0.0, threads=1)
# min_delta 10 (no BCE loss falls by 10): epoch 1 is the best, every later epoch a bad one, so with
# patience 2 training stops after epoch 3 of 5 whatever the numbers are
EARLY = TrainConfig(epochs=5, batch_size=8, lr=1e-2, val_fraction=0.25, patience=2, min_delta=10.0, threads=1)


@pytest.fixture(scope="module")
def ds() -> SyntheticWindows:
    return SyntheticWindows(episodes=8, windows_per_episode=3, seed=0)


def interrupt_after(monkeypatch: pytest.MonkeyPatch, n: int) -> list[int]:
    """Make ``train`` die (KeyboardInterrupt) right after its ``n``-th epoch state is on disk."""
    real, calls = train_mod._save_resume, []

    def save_then_die(path, state):
        real(path, state)
        calls.append(len(state["epochs"]))
        if len(calls) == n:
            raise KeyboardInterrupt

    monkeypatch.setattr(train_mod, "_save_resume", save_then_die)
    return calls


def without_seconds(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "seconds"} for r in rows]


def assert_same_model(a: torch.nn.Module, b: torch.nn.Module) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert list(sa) == list(sb)
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k


def saved_state(directory: Path) -> dict:
    return torch.load(directory / RESUME_FILE, map_location="cpu", weights_only=False)


def test_interrupted_and_resumed_equals_uninterrupted(ds, tmp_path, monkeypatch):
    ref, ref_hist = train(MODEL, ds, None, NO_VAL, seed=5, progress=False, resume_dir=tmp_path / "a")
    assert [r["epoch"] for r in ref_hist.epochs] == [1, 2, 3] and ref_hist.best_epoch == 3  # no val: the last
    assert len(saved_state(tmp_path / "a")["epochs"]) == 3  # train() leaves the state; the pipeline removes it

    calls = interrupt_after(monkeypatch, 1)
    with pytest.raises(KeyboardInterrupt):
        train(MODEL, ds, None, NO_VAL, seed=5, progress=False, resume_dir=tmp_path / "b")
    assert calls == [1]
    state = saved_state(tmp_path / "b")
    assert without_seconds(state["epochs"]) == without_seconds(ref_hist.epochs[:1])
    monkeypatch.undo()

    model, hist = train(MODEL, ds, None, NO_VAL, seed=5, progress=False, resume_dir=tmp_path / "b")
    assert_same_model(model, ref)
    assert without_seconds(hist.epochs) == without_seconds(ref_hist.epochs)
    assert (hist.best_epoch, hist.stopped_early, hist.fingerprint, hist.pos_weight) == (
        ref_hist.best_epoch, ref_hist.stopped_early, ref_hist.fingerprint, ref_hist.pos_weight)
    # the row of epoch 1 is the one the interrupted run measured, its time included
    assert hist.epochs[0]["seconds"] == state["epochs"][0]["seconds"]
    assert len(saved_state(tmp_path / "b")["epochs"]) == 3


def test_resume_keeps_early_stopping_state(ds, tmp_path, monkeypatch):
    ref, ref_hist = train(MODEL, ds, None, EARLY, seed=2, progress=False, resume_dir=tmp_path / "ref")
    assert [r["epoch"] for r in ref_hist.epochs] == [1, 2, 3]
    assert ref_hist.stopped_early and ref_hist.best_epoch == 1 and ref_hist.n_val > 0
    assert ref_hist.best_val_loss == ref_hist.epochs[0]["val_loss"]

    # killed after epoch 2: one bad epoch so far; the resumed run must count it (else it runs 4 epochs)
    interrupt_after(monkeypatch, 2)
    with pytest.raises(KeyboardInterrupt):
        train(MODEL, ds, None, EARLY, seed=2, progress=False, resume_dir=tmp_path / "b")
    state = saved_state(tmp_path / "b")
    assert (state["bad_epochs"], state["best_epoch"], state["stopped_early"]) == (1, 1, False)
    monkeypatch.undo()
    model, hist = train(MODEL, ds, None, EARLY, seed=2, progress=False, resume_dir=tmp_path / "b")
    assert_same_model(model, ref)  # epoch 1's weights, from the saved best state
    assert without_seconds(hist.epochs) == without_seconds(ref_hist.epochs)
    assert (hist.best_epoch, hist.stopped_early, hist.best_val_loss) == (1, True, ref_hist.best_val_loss)

    # killed after the stopping epoch was saved: the resumed call trains nothing more
    interrupt_after(monkeypatch, 3)
    with pytest.raises(KeyboardInterrupt):
        train(MODEL, ds, None, EARLY, seed=2, progress=False, resume_dir=tmp_path / "c")
    monkeypatch.undo()
    calls = interrupt_after(monkeypatch, 99)
    model, hist = train(MODEL, ds, None, EARLY, seed=2, progress=False, resume_dir=tmp_path / "c")
    assert calls == []  # no epoch ran
    assert_same_model(model, ref)
    assert without_seconds(hist.epochs) == without_seconds(ref_hist.epochs) and hist.stopped_early


def test_state_of_another_run_is_refused(ds, tmp_path):
    one = TrainConfig(epochs=1, batch_size=8, lr=1e-2, val_fraction=0.0, threads=1)
    train(MODEL, ds, None, one, seed=0, progress=False, resume_dir=tmp_path)
    path = tmp_path / RESUME_FILE
    before = path.read_bytes()
    other_model = replace(MODEL, lstm_hidden=5)
    for kwargs, differs in (
        (dict(model_config=MODEL, cfg=one, seed=1), "seed"),
        (dict(model_config=MODEL, cfg=TrainConfig(epochs=1, batch_size=8, lr=2e-2, val_fraction=0.0, threads=1),
              seed=0), "train_config"),
        (dict(model_config=other_model, cfg=one, seed=0), "model_config"),
        (dict(model_config=MODEL, cfg=TrainConfig(epochs=2, batch_size=8, lr=1e-2, val_fraction=0.0, threads=1),
              seed=1), "seed, train_config"),
    ):
        with pytest.raises(UserError) as err:
            train(kwargs["model_config"], ds, None, kwargs["cfg"], seed=kwargs["seed"], progress=False,
                  resume_dir=tmp_path)
        assert str(err.value) == f"--resume: {path} belongs to another training run (differs in {differs})"
    other_data = SyntheticWindows(episodes=8, windows_per_episode=3, seed=1)
    with pytest.raises(UserError, match=r"another training run \(differs in fingerprint\)$"):
        train(MODEL, other_data, None, one, seed=0, progress=False, resume_dir=tmp_path)
    assert path.read_bytes() == before  # a refused resume leaves the state as it was


def test_torn_or_foreign_state_is_refused(ds, tmp_path):
    one = TrainConfig(epochs=1, batch_size=8, lr=1e-2, val_fraction=0.0, threads=1)
    train(MODEL, ds, None, one, seed=0, progress=False, resume_dir=tmp_path / "ok")
    whole = (tmp_path / "ok" / RESUME_FILE).read_bytes()
    foreign = tmp_path / "foreign.pt"
    torch.save({"model": {}}, foreign)  # a torch file without a signature
    for name, data in (("torn", whole[: len(whole) // 2]), ("garbage", b"not a torch file\n" * 10),
                       ("empty", b""), ("foreign", foreign.read_bytes())):
        d = tmp_path / name
        d.mkdir()
        (d / RESUME_FILE).write_bytes(data)
        with pytest.raises(UserError) as err:
            train(MODEL, ds, None, one, seed=0, progress=False, resume_dir=d)
        msg = str(err.value)
        assert "\n" not in msg and msg.startswith(f"--resume: {d / RESUME_FILE} is not a readable training state (")
        assert msg.endswith("); delete it to start over")
        assert (d / RESUME_FILE).read_bytes() == data


# -- the pipeline through the CLI ------------------------------------------------------------------
@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    from risk_plugin.data.generate import GenerateConfig, generate
    from risk_plugin.sim.frames import RecordConfig

    out = tmp_path_factory.mktemp("resume_data") / "data"
    generate(GenerateConfig(episodes=4, seed=3, record=RecordConfig(cameras=("left",), image_size=32)), out=out,
             workers=1, progress=False)
    return out


def _train_argv(data: Path, out: Path, cfg: Path, *extra: str, columns: str | None = "speed_mps,accel_mps2"
                ) -> list[str]:
    return ["train", "--data", str(data), "--out", str(out), "--cameras", "left", "--stride", "8", "--config",
            str(cfg), "--val-fraction", "0", "--mc-samples", "2", "--no-progress", "--seed", "1",
            *(["--state-columns", columns] if columns else []), *extra]


def test_cli_leftover_state_needs_resume_and_goes_after_training(data, tmp_path, monkeypatch, one_torch_thread):
    from risk_plugin.model import checkpoint

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY_MODEL_TOML.replace("epochs = 1", "epochs = 2"))
    out = tmp_path / "m"
    out.mkdir()
    (out / RESUME_FILE).write_bytes(b"left over")
    msg = one_line_error(*run_cli(_train_argv(data, out, cfg))[::2])
    assert "--resume" in msg and RESUME_FILE in msg and str(out) in msg
    assert sorted(p.name for p in out.iterdir()) == [RESUME_FILE]  # refused before any work

    # --force starts over: the leftover is dropped, the model saved, and no state is left behind
    rc, _, err = run_cli(_train_argv(data, out, cfg, "--force"))
    assert rc == 0, err
    assert not (out / RESUME_FILE).exists() and (out / checkpoint.META).is_file()
    ref, ref_meta = checkpoint.load(out)
    assert [r["epoch"] for r in ref_meta["history"]["epochs"]] == [1, 2]
    # --state-columns: the data's state is x, y, heading, speed, accel, then the camera mount
    assert ref_meta["state_columns"][3:5] == ["speed_mps", "accel_mps2"]
    assert ref_meta["model_config"].state_used == (3, 4) and ref.state_branch.ih.weight.shape[1] == 2 + 2

    # killed after epoch 1, then --resume: the model of the uninterrupted run, and the state is gone
    out2 = tmp_path / "m2"
    interrupt_after(monkeypatch, 1)
    rc, _, err = run_cli(_train_argv(data, out2, cfg))
    assert rc == 130, err
    assert (out2 / RESUME_FILE).is_file() and not (out2 / checkpoint.META).exists()
    monkeypatch.undo()
    assert "--resume" in one_line_error(*run_cli(_train_argv(data, out2, cfg))[::2])
    other = one_line_error(*run_cli(_train_argv(data, out2, cfg, "--resume", columns=None))[::2])
    assert other.endswith("belongs to another training run (differs in model_config)")  # all state columns
    rc, _, err = run_cli(_train_argv(data, out2, cfg, "--resume"))
    assert rc == 0, err
    assert not (out2 / RESUME_FILE).exists()
    model, meta = checkpoint.load(out2)
    assert_same_model(model, ref)
    assert without_seconds(meta["history"]["epochs"]) == without_seconds(ref_meta["history"]["epochs"])
    assert "--resume" in json.loads((out2 / checkpoint.META).read_text())["command"]


def test_resume_never_replaces_a_finished_model(data, tmp_path, one_torch_thread):
    """--resume continues an interrupted training; on a finished model it says so and exits 0 (as
    generate --resume does), leaving the model as it was."""
    from risk_plugin.model import checkpoint

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY_MODEL_TOML)
    out = tmp_path / "m"
    rc, _, err = run_cli(_train_argv(data, out, cfg))
    assert rc == 0, err
    before = (out / checkpoint.META).read_bytes()
    rc, stdout, err = run_cli(_train_argv(data, out, cfg, "--resume", "--seed", "7"))
    assert rc == 0, err
    assert "already holds a finished model: nothing to resume" in stdout
    assert (out / checkpoint.META).read_bytes() == before
    # the library itself still refuses to train over it
    from risk_plugin.learn.train_pipeline import check_model_out

    with pytest.raises(UserError, match="already holds a model"):
        check_model_out(out, force=False)


def test_serve_mc_scope_saves_the_same_weights_for_head_serving(data, tmp_path, one_torch_thread):
    """train --serve-mc-scope head: the weights of a Gal-trained run, saved with mc_scope head and the
    provenance recorded; the served model's passes share the ConvLSTM."""
    from risk_plugin.model import checkpoint

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY_MODEL_TOML)
    rc, _, err = run_cli(_train_argv(data, tmp_path / "gal", cfg))
    assert rc == 0, err
    rc, _, err = run_cli(_train_argv(data, tmp_path / "head", cfg, "--serve-mc-scope", "head",
                                     "--serve-flag-time-constant", "0.72"))
    assert rc == 0, err
    gal, gal_meta = checkpoint.load(tmp_path / "gal")
    head, meta = checkpoint.load(tmp_path / "head")
    assert gal_meta["model_config"].mc_scope == "gal" and "served_as" not in gal_meta
    assert "serving" not in gal_meta
    assert meta["model_config"].mc_scope == "head"
    assert meta["served_as"] == {"trained_mc_scope": "gal", "served_mc_scope": "head"}
    assert meta["serving"] == {"flag_time_constant_s": 0.72}  # what the plugin then flags on by default
    assert "0.72-s time constant" in (tmp_path / "head" / "MODEL_CARD.md").read_text()
    msg = one_line_error(*run_cli(_train_argv(data, tmp_path / "bad", cfg, "--serve-flag-time-constant", "-1"))[::2])
    assert "serve_flag_time_constant_s" in msg or "--serve-flag-time-constant" in msg
    assert_same_model(head, gal)  # the same training, bit for bit; only the masks' place differs
