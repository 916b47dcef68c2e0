"""The zoo registry and the CLI's start: the static table agrees with the adapters, and `--help`, `list` and the
light modules import none of jax, numpyro, arviz or matplotlib."""

import argparse
import importlib
import pkgutil
import subprocess
import sys

import pytest

from spatialzoo import zoo

HEAVY = ("jax", "numpyro", "arviz", "matplotlib", "matplotlib.pyplot")


@pytest.mark.parametrize("name", list(zoo.REGISTRY))
def test_registry_line_agrees_with_the_adapter(name):
    entry, model = zoo.REGISTRY[name], zoo.get(name)
    assert (model.name, model.samplers, model.summary) == (name, entry.samplers, entry.summary)
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    if model.add_commands is not None:
        model.add_commands(sub)
    registered = {action.dest: action.help for action in sub._choices_actions}
    assert registered == dict(entry.commands)


def test_unknown_model_is_a_value_error():
    with pytest.raises(ValueError, match="known models"):
        zoo.get("nosuch")
    assert zoo.command_owner("rfid") == "rfid" and zoo.command_owner("fit") is None


def _run(code: str) -> tuple[list[str], str]:
    """Run ``code`` in a fresh interpreter: the HEAVY modules it loaded, and whether JAX's 64-bit floats are on
    after it ("none": jax not loaded)."""
    tail = ("\nimport sys\nprint(' '.join(sorted(sys.modules)))\n"
            "print(sys.modules['jax'].config.jax_enable_x64 if 'jax' in sys.modules else 'none')")
    out = subprocess.run([sys.executable, "-c", code + tail], capture_output=True, text=True,
                         check=True).stdout.splitlines()
    return [m for m in HEAVY if m in out[-2].split()], out[-1]


def _loaded(code: str) -> list[str]:
    return _run(code)[0]


@pytest.mark.parametrize("argv", [["--help"], ["list"]])
def test_help_and_list_import_nothing_heavy(argv):
    code = ("import contextlib, io\nfrom spatialzoo import cli\n"
            f"with contextlib.redirect_stdout(io.StringIO()):\n    try:\n        cli.main({argv!r})\n"
            "    except SystemExit:\n        pass")
    assert _loaded(code) == []


@pytest.mark.parametrize("module", ["spatialzoo", "spatialzoo.data.dpgmm", "spatialzoo.data.rfid",
                                    "spatialzoo.config", "spatialzoo.figures", "spatialzoo.numeric"])
def test_light_modules_stay_light(module):
    assert _loaded(f"import {module}") == []


def _all_modules() -> list[str]:
    """Every module of the distribution's packages (pyproject's package list)."""
    names = []
    for pkg in ("spatialzoo", "spatialzoo.zoo", "spatialzoo.experiments", "spatialzoo.models", "spatialzoo.inference",
                "spatialzoo.data"):
        names += [pkg] + [f"{pkg}.{m.name}" for m in pkgutil.iter_modules(importlib.import_module(pkg).__path__)]
    return names


@pytest.mark.parametrize("module", _all_modules())
def test_no_pyplot_and_no_jax_setting_at_import(module):
    """No module imports matplotlib's pyplot at import, not even through arviz (0.2x imports pyplot itself), and
    none switches JAX's 64-bit floats on."""
    loaded, x64 = _run(f"import {module}")
    assert "matplotlib.pyplot" not in loaded and "arviz" not in loaded
    assert x64 in ("none", "False")


def test_a_sampler_started_without_64_bit_floats_switches_them_on_and_says_so():
    code = ("import warnings, numpy as np\nfrom spatialzoo.inference import dpgmm\nfrom spatialzoo.models import dpgmm as m\n"
            "with warnings.catch_warnings(record=True) as w:\n    warnings.simplefilter('always')\n"
            "    d = dpgmm.sample_gibbs(np.random.default_rng(0).normal(size=(12, 2)), m.DPGMMConfig(), chains=1, "
            "draws=2, warmup=0, progress=False)\n"
            "assert any('64-bit floats' in str(x.message) for x in w), [str(x.message) for x in w]\n"
            "assert d.posterior['log_joint'].dtype == np.float64")
    assert _run(code)[1] == "True"
