"""The rfid zoo adapter and CLI: fit with both samplers, config validation."""

import json

import arviz as az
import numpy as np
import pytest

from spatialzoo import cli
from spatialzoo.zoo import RunSettings
from spatialzoo.zoo import rfid as zoo_rfid


@pytest.fixture(scope="module")
def office():
    return zoo_rfid.load_data(None)


def test_cli_fit_pf_writes_inference_data(tmp_path):
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"n_particles": 200}))
    rc = cli.main(["fit", "rfid", "--sampler", "pf", "--chains", "2", "--draws", "100", "--config", str(cfg),
                   "--no-progress", "--out", str(tmp_path)])
    assert rc == 0
    idata = az.from_netcdf(tmp_path / "pf.nc")
    assert idata.posterior.tag_x.dims == ("chain", "draw", "tag") and idata.posterior.tag_x.shape == (2, 100, 28)
    assert idata.posterior.attrs["sampling_seconds"] > 0
    assert json.loads((tmp_path / "run.json").read_text())["model"] == "rfid"


def test_fit_pf_maps_tags_close_to_truth(office):
    idata = zoo_rfid.fit("pf", office, zoo_rfid.load_config({"n_particles": 1000}),
                         RunSettings(chains=2, draws=200, seed=1, progress=False))
    table = zoo_rfid.tag_error_table({"pf": idata}, office)
    assert table.median_error_m[0] < 0.2 and table.mean_error_m[0] < 0.5
    # the draws are resampled particles: chains agree for most tags
    summary = az.summary(idata, var_names=["tag_x"], round_to="none")
    assert np.mean(summary.r_hat < 1.1) > 0.8


@pytest.mark.slow
def test_fit_numpyro_maps_tags_close_to_truth(office):
    cfg = zoo_rfid.load_config({"n_particles": 300})
    settings = RunSettings(chains=1, draws=60, warmup=60, seed=0, progress=False)
    nuts = zoo_rfid.fit("numpyro", office, cfg, settings)
    gains = {"tag_gain"} if cfg.tag_gain_sd > 0 else set()  # the twin samples the tags' gains (default 0.5)
    assert set(nuts.posterior.data_vars) == {"tag_x", "tag_y"} | gains and "diverging" in nuts.sample_stats
    table = zoo_rfid.tag_error_table({"numpyro": nuts}, office)
    assert table.median_error_m[0] < 0.2


def test_both_samplers_put_one_prior_box_on_each_tag(office, monkeypatch):
    """``fit rfid``'s tag filters and its numpyro twin get the same uniform prior (``inference.rfid.prior_boxes``
    for the config's max_range and init): the box of half-width max_range around the first detection (init
    first) or around every detecting antenna (init readings), and the filter weights a particle outside it 0."""
    from spatialzoo.inference import particle_filter
    from spatialzoo.inference import rfid as inf

    class Seen(Exception):
        pass

    boxes = {}

    def run(model, *args, **kwargs):
        boxes["pf"] = (model.box_low, model.box_high)
        x = np.stack([model.box_low - 0.01, model.box_high + 0.01, 0.5 * (model.box_low + model.box_high)], 1)
        lw = model.log_observation(0, x)
        assert np.all(lw[:, :2] == -np.inf) and np.all(np.isfinite(lw[:, 2]))
        raise Seen

    def nuts(log, sensor, ids, low, high, **kwargs):
        boxes["numpyro"] = (low, high)
        raise Seen

    monkeypatch.setattr(particle_filter, "run", run)
    monkeypatch.setattr(inf, "nuts_tag_locations", nuts)
    settings = RunSettings(chains=1, draws=10, warmup=10, progress=False)
    found = {}
    for init in ("first", "readings"):
        cfg = zoo_rfid.load_config({"init": init, "max_range": 5.0})
        for sampler in ("pf", "numpyro"):
            with pytest.raises(Seen):
                zoo_rfid.fit(sampler, office, cfg, settings)
        for a, b in zip(boxes["pf"], boxes["numpyro"]):
            np.testing.assert_array_equal(a, b)
        found[init] = boxes["pf"]
    low, high = found["first"]
    np.testing.assert_allclose(high - low, 10.0)
    assert np.all(found["readings"][0] <= low) and np.all(found["readings"][1] >= high)
    assert np.any(found["readings"][1] - found["readings"][0] > 10.5)


@pytest.mark.parametrize("raw, field", [({"n_particles": 1}, "n_particles"), ({"kind": "both"}, "kind"),
                                        ({"sensor": "magic"}, "sensor"), ({"bogus": 1}, "unknown"),
                                        ({"negative": "yes"}, "negative"), ({"max_range": 0.1}, "max_range"),
                                        ({"map_outlier": 1.0}, "map_outlier"), ({"rssi_unit": "dB"}, "rssi_unit"),
                                        ({"init": "box"}, "init")])
def test_bad_config_refused(raw, field):
    with pytest.raises(ValueError, match=field):
        zoo_rfid.load_config(raw)


def test_cli_bad_data_is_an_error(tmp_path, capsys):
    rc = cli.main(["fit", "rfid", "--sampler", "pf", "--data", str(tmp_path / "nope"), "--out", str(tmp_path)])
    assert rc == 2 and "readings" in capsys.readouterr().err


def test_cli_localize_refuses_unmapped_tags_before_the_setup(tmp_path, monkeypatch, capsys):
    """A --data log reading a tag the training logs never read is refused before the sensor model is learned
    and the tags are mapped (SupermarketSetup must not even start)."""
    import dataclasses

    import pandas as pd

    from spatialzoo.data import rfid as data

    log = data.supermarket_logs("test", 0.05)[0]
    mapped = set().union(*(set(lg.readings.tag) for lg in data.supermarket_logs("train", 0.05)))
    keep = log.readings.tag.isin(mapped).to_numpy()
    log = data.RFIDLog(log.readings[keep].reset_index(drop=True), log.poses, log.antennas, log.world,
                       np.asarray(log.cycle)[keep])
    tags = pd.concat([log.world.tags, pd.DataFrame({"tag": ["X999"], "x": [5.0], "y": [5.0]})], ignore_index=True)
    readings = log.readings.copy()
    readings.loc[3, "tag"] = "X999"
    odd = data.RFIDLog(readings, log.poses, log.antennas, dataclasses.replace(log.world, tags=tags), log.cycle)
    data.save_log(odd, tmp_path / "odd")

    def no_setup(*args, **kwargs):
        raise AssertionError("the expensive setup ran before the tag check")

    monkeypatch.setattr(zoo_rfid.experiments, "SupermarketSetup", no_setup)
    rc = cli.main(["rfid", "localize", "--data", str(tmp_path / "odd"), "--scale", "0.05",
                   "--out", str(tmp_path / "out")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "readings.tag: 1 tag(s) not in the tag map" in err and "X999" in err


def test_fit_pf_reports_an_interrupt(office, monkeypatch, interrupt_progress):
    """An interrupted ``fit rfid --sampler pf`` (KeyboardInterrupt on the filters' third step, init first) keeps
    the partly filtered draws, with attrs interrupted = 1 and a warning; a finished one has interrupted = 0."""
    cfg = zoo_rfid.load_config({"n_particles": 50, "init": "first"})
    settings = RunSettings(chains=1, draws=20, seed=0, progress=False)
    interrupt_progress(3)
    with pytest.warns(RuntimeWarning, match="interrupted after 3 of"):
        idata = zoo_rfid.fit("pf", office, cfg, settings)
    assert idata.posterior.attrs["interrupted"] == 1 and idata.posterior.tag_x.shape == (1, 20, 28)
    monkeypatch.undo()
    assert zoo_rfid.fit("pf", office, cfg, settings).posterior.attrs["interrupted"] == 0
