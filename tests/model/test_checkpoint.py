"""Checkpoint round trip; every kind of broken or mismatched checkpoint is a one-line UserError."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from risk_plugin import __version__
from risk_plugin.errors import UserError
from risk_plugin.model.checkpoint import check_compatible, load, read_meta, save
from risk_plugin.model.dpm import DPM, ModelConfig, mc_predict

CFG = ModelConfig(cameras=("left", "dash"), image_size=32, state_dim=3, action_dim=2, stem_channels=4,
                  stem_stride=4, filters=4, lstm_hidden=6, head_hidden=8)


def _model() -> DPM:
    torch.manual_seed(0)
    model = DPM(CFG)
    model.set_normalization(state_mean=torch.tensor([1.0, 2.0, 3.0]), state_std=torch.tensor([0.5, 1.0, 2.0]),
                            action_mean=torch.tensor([0.1, -0.1]), action_std=torch.tensor([1.5, 2.5]))
    return model


def _batch() -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    return {"images": torch.randint(0, 256, (2, 2, 5, 3, 32, 32), generator=g, dtype=torch.uint8),
            "state": torch.randn(2, 5, 3, generator=g), "action": torch.randn(2, 5, 2, generator=g)}


def _saved(tmp_path: Path) -> Path:
    return save(tmp_path / "ckpt", _model(), {"training_data_fingerprint": "abc123", "metrics": {"accuracy": 0.9}})


def test_round_trip_same_predictions(tmp_path: Path) -> None:
    model = _model()
    d = save(tmp_path / "ckpt", model, {"training_data_fingerprint": "abc123", "metrics": {"accuracy": 0.9}})
    assert sorted(p.name for p in d.iterdir()) == ["model.json", "model.safetensors"]
    loaded, meta = load(d)
    assert meta["model_config"] == CFG
    assert meta["project_version"] == __version__
    assert meta["cameras"] == ["left", "dash"] and meta["image_size"] == 32 and meta["inputs"] == CFG.inputs
    assert meta["training_data_fingerprint"] == "abc123" and meta["metrics"] == {"accuracy": 0.9}
    assert meta["normalization"]["state_std"] == [0.5, 1.0, 2.0]
    for (k, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items(), strict=True):
        assert torch.equal(a, b), k
    batch = _batch()
    assert torch.equal(mc_predict(model, batch, 5, seed=3), mc_predict(loaded, batch, 5, seed=3))
    # weights are safetensors (8-byte header length, then a JSON header), not a pickle
    assert (d / "model.safetensors").read_bytes()[8:9] == b"{"


def test_missing_files(tmp_path: Path) -> None:
    with pytest.raises(UserError, match="not found"):
        load(tmp_path / "nope")
    d = _saved(tmp_path)
    (d / "model.safetensors").unlink()
    with pytest.raises(UserError, match="missing model.safetensors"):
        load(d)
    d = _saved(tmp_path)
    (d / "model.json").unlink()
    with pytest.raises(UserError, match="missing model.json"):
        load(d)


def test_corrupt_files(tmp_path: Path) -> None:
    d = _saved(tmp_path)
    (d / "model.json").write_text("{not json")
    with pytest.raises(UserError, match="not valid JSON"):
        load(d)
    d = _saved(tmp_path)
    data = (d / "model.safetensors").read_bytes()
    (d / "model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(UserError, match="corrupt"):
        load(d)
    (d / "model.safetensors").write_bytes(b"\x80\x04garbage-pickle")
    with pytest.raises(UserError, match="corrupt"):
        load(d)


def _edit_json(d: Path, fn) -> None:
    doc = json.loads((d / "model.json").read_text())
    fn(doc)
    (d / "model.json").write_text(json.dumps(doc))


def test_config_mismatches_name_the_field(tmp_path: Path) -> None:
    d = _saved(tmp_path)
    _edit_json(d, lambda doc: doc["model_config"].update(state_dim=12))
    with pytest.raises(UserError, match=r"state_dim 12 in model.json but weight state_mean has shape \[3\]"):
        load(d)
    d = _saved(tmp_path)
    _edit_json(d, lambda doc: doc["model_config"].update(filters=5))
    with pytest.raises(UserError, match=r"filters 5,.* in model.json but weight convlstm.0"):
        load(d)
    d = _saved(tmp_path)
    _edit_json(d, lambda doc: doc["model_config"].update(colour="red"))
    with pytest.raises(UserError, match="unknown key.*colour"):
        load(d)
    d = _saved(tmp_path)
    _edit_json(d, lambda doc: doc["model_config"].update(inputs="images"))
    with pytest.raises(UserError, match="disagrees with model_config|unexpected weight"):
        load(d)
    d = _saved(tmp_path)
    _edit_json(d, lambda doc: doc.update(cameras=["dash"]))
    with pytest.raises(UserError, match="cameras"):
        load(d)
    d = _saved(tmp_path)
    _edit_json(d, lambda doc: doc["normalization"].update(state_mean=[9.0, 9.0, 9.0]))
    with pytest.raises(UserError, match="normalization state_mean"):
        load(d)


def test_weights_from_another_model(tmp_path: Path) -> None:
    d = _saved(tmp_path)
    other = save(tmp_path / "other", DPM(ModelConfig(cameras=("left", "dash"), image_size=32, stem_stride=4,
                                                     inputs="images", stem_channels=4, filters=4, head_hidden=8)))
    (d / "model.safetensors").write_bytes((other / "model.safetensors").read_bytes())
    with pytest.raises(UserError, match="missing weight"):
        load(d)


def test_check_compatible(tmp_path: Path) -> None:
    meta = read_meta(_saved(tmp_path))
    check_compatible(meta, cameras=["left", "dash"], image_size=32, inputs=CFG.inputs, seq_len=5)
    with pytest.raises(UserError, match="trained on cameras left,dash but the data provides dash,left"):
        check_compatible(meta, cameras=["dash", "left"])
    with pytest.raises(UserError, match="32x32"):
        check_compatible(meta, image_size=64)
    with pytest.raises(UserError, match="5-frame"):
        check_compatible(meta, seq_len=4)


def test_reserved_meta_keys_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="reserved"):
        save(tmp_path / "x", _model(), {"cameras": ["x"]})
