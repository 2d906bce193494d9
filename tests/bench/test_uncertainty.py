"""`risk-plugin bench uncertainty`'s prediction timings run on the shipped model: its warning head reads
the conflict sensor and its familiarity scores the pictures and the sensors, and the bench feeds both
rows of the width they take (a bench that lags the model fails here, not in a user's hands)."""
from __future__ import annotations


def test_prediction_timings_run_every_signal_of_the_shipped_model(one_torch_thread):
    from risk_plugin.bench.uncertainty import _prediction_ms
    from risk_plugin.model.checkpoint import load
    from risk_plugin.model.shipped import shipped_model_dir

    model, _ = load(shipped_model_dir())
    rows = _prediction_ms(model, model.familiarity, samples=4, gal_samples=2, repeats=1, machine={})
    by_signal = {r["signal"]: r for r in rows}
    assert set(by_signal) == {"served", "with_ood", "gal_std", "warning_head"}
    assert by_signal["served"]["ratio_to_served"] == 1.0
    assert all(r["value"] > 0 and r["unit"] == "ms" for r in rows)
