"""Chapter 3 on a world the project did not simulate (issue 13's targets), through the user's commands.

Generates the L corridor of ``scripts/alt_rfid_generator.py`` (its own antenna pattern, multipath, per-tag
gains, dBm readings, text ids), writes it in the documented file formats and measures

1. tag mapping with known poses and true tags (``fit rfid --sampler pf``, default config (tag gains) but rssi_unit
   dbm; also without tag gains):
   target mean error <= 0.15 m, no tag over 1 m;
2. ``rfid bootstrap`` without the tags file: target mean error of its tags.csv <= 0.25 m;
3. ``rfid localize`` of a second log of the world with the bootstrapped tags.csv and sensor.json: target mean
   position error <= 0.5 m;

and prints one markdown table of what it measured (met or not).

    .venv/bin/python scripts/quality_rfid.py --out runs/quality-rfid [--iterations 10 --mcl-particles 1000]
"""

import argparse
import json
import shutil
import time
from pathlib import Path

import numpy as np
import pandas as pd

import spatialzoo
from spatialzoo import cli
from spatialzoo.data import rfid as data
from spatialzoo.runner import markdown_table
from spatialzoo.zoo import RunSettings
from spatialzoo.zoo import rfid as zoo

HERE = Path(__file__).resolve().parent


def _generator():
    import importlib.util

    spec = importlib.util.spec_from_file_location("alt_rfid_generator", HERE / "alt_rfid_generator.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--seed", type=int, default=0, help="world and logs")
    parser.add_argument("--particles", type=int, default=500, help="per tag, mapping and bootstrapping")
    parser.add_argument("--iterations", type=int, default=10, help="bootstrapping iterations")
    parser.add_argument("--kind", default="combined", help="bootstrapped model kind")
    parser.add_argument("--mcl-particles", type=int, default=1000)
    parser.add_argument("--grid", nargs=4, default=None, metavar=("U_MIN", "U_MAX", "V_MIN", "V_MAX"),
                        help="rfid bootstrap --grid (default: its default)")
    args = parser.parse_args(argv)
    out = args.out
    mapping, test = _generator().alt_logs(args.seed)
    data.save_log(mapping, out / "map")
    data.save_log(test, out / "test")
    blind = out / "blind"  # the mapping log without its tags file
    for suffix in ("readings.csv", "poses.csv", "antennas.csv", "map.npz"):
        shutil.copy(f"{out / 'map'}_{suffix}", f"{blind}_{suffix}")
    truth = mapping.world.tags.set_index("tag")
    rows = []

    start = time.perf_counter()
    log = zoo.load_data(str(out / "map"))
    cfg = zoo.load_config({"rssi_unit": "dbm", "n_particles": args.particles})
    idata = zoo.fit("pf", log, cfg, RunSettings(chains=1, draws=500, seed=args.seed, progress=True))
    ids, xy = zoo.experiments.posterior_means(idata)
    err = np.hypot(*(xy - truth.loc[ids, ["x", "y"]].to_numpy(float)).T)
    rows.append({"measure": "mapped tags (true tags, fit rfid pf): mean / max error [m]",
                 "value": f"{err.mean():.3f} / {err.max():.3f}", "target": "<= 0.15 / <= 1.0",
                 "met": bool(err.mean() <= 0.15 and err.max() <= 1.0), "seconds": time.perf_counter() - start})
    start = time.perf_counter()
    plain = zoo.fit("pf", log, zoo.load_config({"rssi_unit": "dbm", "n_particles": args.particles, "tag_gain_sd": 0}),
                    RunSettings(chains=1, draws=500, seed=args.seed, progress=True))
    ids, xy = zoo.experiments.posterior_means(plain)
    gerr = np.hypot(*(xy - truth.loc[ids, ["x", "y"]].to_numpy(float)).T)
    rows.append({"measure": "for comparison, without tag gains (config tag_gain_sd 0, the thesis): mean / max [m]",
                 "value": f"{gerr.mean():.3f} / {gerr.max():.3f}", "target": "-", "met": None,
                 "seconds": time.perf_counter() - start})
    start = time.perf_counter()
    thesis = zoo.fit("pf", log, zoo.load_config({"rssi_unit": "dbm", "n_particles": args.particles, "init": "first"}),
                     RunSettings(chains=1, draws=500, seed=args.seed, progress=True))
    ids, xy = zoo.experiments.posterior_means(thesis)
    terr = np.hypot(*(xy - truth.loc[ids, ["x", "y"]].to_numpy(float)).T)
    rows.append({"measure": "for comparison, the thesis' sequential filter (config init first): mean / max [m], "
                            "tags > 1 m", "value": f"{terr.mean():.3f} / {terr.max():.3f}, {int((terr > 1).sum())}",
                 "target": "-", "met": None, "seconds": time.perf_counter() - start})

    start = time.perf_counter()
    boot = out / "boot"
    rc = cli.main(["rfid", "bootstrap", "--data", str(blind), "--rssi-unit", "dbm", "--kind", args.kind,
                   "--iterations", str(args.iterations), "--particles", str(args.particles), "--seed",
                   str(args.seed), "--out", str(boot)] + (["--grid", *args.grid] if args.grid else []))
    assert rc == 0
    tags = pd.read_csv(boot / "tags.csv", dtype={"id": str}).set_index("id")
    berr = np.hypot(*(tags[["x", "y"]].to_numpy(float) - truth.loc[tags.index, ["x", "y"]].to_numpy(float)).T)
    grid = " ".join(args.grid) if args.grid else "default"
    rows.append({"measure": f"bootstrapped without true tags ({args.kind}, {args.iterations} it., grid {grid}): mean "
                            "/ max error [m]", "value": f"{berr.mean():.3f} / {berr.max():.3f}", "target": "<= 0.25",
                 "met": bool(berr.mean() <= 0.25), "seconds": time.perf_counter() - start})

    start = time.perf_counter()
    rc = cli.main(["rfid", "localize", "--data", str(out / "test"), "--tags", str(boot / "tags.csv"), "--sensor",
                   str(boot / "sensor.json"), "--model", args.kind, "--particles", str(args.mcl_particles),
                   "--seed", str(args.seed), "--out", str(out / "loc")])
    assert rc == 0
    loc = pd.read_csv(out / "loc" / "localization.csv").iloc[0]
    rows.append({"measure": "localization of the second log, bootstrapped map: mean position error [m] "
                            "(weighted mean / best particle / most likely particle's path)",
                 "value": f"{loc.position_error_m_mean:.3f} / {loc.position_error_m_best:.3f} / "
                          f"{loc.position_error_m_path:.3f}", "target": "<= 0.5 (mean)",
                 "met": bool(loc.position_error_m_mean <= 0.5), "seconds": time.perf_counter() - start})
    table = pd.DataFrame(rows)
    text = (f"# RFID quality on the alternative generator (seed {args.seed})\n\nmapping log {mapping.duration:.0f} s, "
            f"{len(mapping.readings)} readings of {mapping.readings.tag.nunique()} tags; second log "
            f"{test.duration:.0f} s; {args.particles} particles per tag, MCL {args.mcl_particles} particles.\n\n"
            + markdown_table(table) + "\n")
    (out / "quality.md").write_text(text)
    (out / "quality.json").write_text(json.dumps(rows, indent=1))
    print(text)


if __name__ == "__main__":
    spatialzoo.enable_x64()  # 64-bit floats for the samplers (spatialzoo's docstring)
    main()
