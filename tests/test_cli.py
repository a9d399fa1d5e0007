"""The command line contract (SPEC §4): exit codes, error messages naming the key, JSON output."""

import json
from pathlib import Path

import numpy as np
import pytest

from warpfiber.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_bad_override_exits_2_naming_the_key(capsys):
    assert main(["run", str(ROOT / "configs" / "quick.toml"), "--set", "fiber.eta=-1"]) == 2
    err = capsys.readouterr().err
    assert "fiber.eta" in err and "> 0" in err


def test_unknown_key_in_file_exits_2(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[bed]\nlenght = 10\n")
    assert main(["run", str(cfg)]) == 2
    assert "bed.lenght" in capsys.readouterr().err


def test_missing_file_exits_2(capsys):
    assert main(["analyze", "no-such-run.h5"]) == 2
    assert "no-such-run.h5" in capsys.readouterr().err


def test_bench_json_has_the_contract_keys(capsys):
    assert main(["bench", "--device", "cpu", "--grains", "400", "--steps", "200", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("device", "n_grains", "n_nodes", "steps", "seconds", "steps_per_s", "grain_steps_per_s"):
        assert key in out, key
    assert out["device"] == "cpu" and out["steps"] == 200 and out["n_nodes"] > 2
    assert out["grain_steps_per_s"] == pytest.approx(out["steps_per_s"] * out["n_grains"])


def test_bench_counts_the_grain_steps_of_every_world(capsys):
    assert main(["bench", "--device", "cpu", "--grains", "400", "--steps", "200", "--worlds", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["n_worlds"] == 2
    assert out["grain_steps_per_s"] == pytest.approx(2 * out["steps_per_s"] * out["n_grains"])
    assert main(["bench", "--device", "cpu", "--worlds", "0"]) == 2
    assert "--worlds" in capsys.readouterr().err
    assert main(["bench", "--device", "cpu", "--view", "--view-repeats", "0"]) == 2
    assert "--view-repeats" in capsys.readouterr().err
    # a register bound is for a CUDA batch's kernel: refused on the CPU in one line
    assert main(["bench", "--device", "cpu", "--grains", "400", "--steps", "2", "--min-blocks", "3"]) == 2
    assert "min_blocks = 3: a bound for a CUDA batch" in capsys.readouterr().err
    # the grains' layout: either order on the CPU too (the same result there), the order in the JSON
    assert main(["bench", "--device", "cpu", "--grains", "400", "--steps", "2", "--grain-order", "spatial",
                 "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["grain_order"] == "spatial"
    from warpfiber.cli import parser
    from warpfiber.model import GRAIN_ORDERS

    bench_cmd = parser()._subparsers._group_actions[0].choices["bench"]
    assert next(a for a in bench_cmd._actions if a.dest == "grain_order").choices == GRAIN_ORDERS


def test_bench_times_the_shipped_reference_state_by_default(capsys):
    """Without --lattice or --from-run, `warpfiber bench` steps the shipped reference run's state:
    the reference bed (L_x = 200, ~10k grains) at the run's dt, its 41-node fiber bent by the drag
    and touching grains (what makes a real step cost more than the lattice's). --lattice with
    --from-run is refused in one line."""
    from warpfiber.bench import REFERENCE_STATE
    from warpfiber.runfile import open_run, read_checkpoint

    arrays, scalars = read_checkpoint(REFERENCE_STATE)
    with open_run(REFERENCE_STATE) as f:
        cfg, dt = f.config(), float(f.attrs["dt"])
    assert (cfg.bed.length, cfg.fiber.length, cfg.fiber.eta) == (200.0, 20.5, 0.1)
    nodes = arrays["node_x"][0]
    assert np.ptp(nodes[:, 1]) < 0.9 * cfg.fiber.length  # bent away from the vertical it was inserted at
    assert (arrays["fc_seg"][0, :, 0] >= 0).sum() >= 10  # grains touching the fiber
    assert main(["bench", "--device", "cpu", "--steps", "10", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["n_grains"] == arrays["grain_x"].shape[1] > 9000 and out["n_nodes"] == 41 and out["dt"] == dt
    assert out["bed"].startswith(str(REFERENCE_STATE)) and out["steps"] == 10
    assert main(["bench", "--device", "cpu", "--lattice", "--from-run", str(REFERENCE_STATE)]) == 2
    assert "--from-run" in capsys.readouterr().err


def test_bench_view_times_both_runs_from_the_same_state(monkeypatch):
    """`bench --view` compares the steps with and without the viewer from one starting state (the
    dragged bed changes over the steps, which would otherwise count as the viewer's cost), in
    alternated pairs, and the viewed runs publish frames to their client."""
    import numpy as np

    import warpfiber.bench as bench_module

    starts, viewed, timed = [], [], bench_module.timed_blocks

    def recording(sim, steps, block, viewer=None, cfg=None):
        starts.append((sim.step_count, sim.state()["grain_x"].copy()))
        viewed.append(viewer is not None)
        return timed(sim, steps, block, viewer, cfg)

    monkeypatch.setattr(bench_module, "timed_blocks", recording)
    out = bench_module.bench("cpu", n_grains=400, steps=400, view=True, view_client="socket", view_repeats=2)
    assert viewed == [False, True, False, True]
    assert all(s[0] == starts[0][0] and np.array_equal(s[1], starts[0][1]) for s in starts)
    assert len(out["view_overheads"]) == 2 and out["view_overhead"] == np.median(out["view_overheads"])
    assert out["view_frames"] >= 1 and out["steps_per_s_view"] > 0 and out["steps_per_s_no_view"] > 0


def test_every_argument_of_every_command_has_help():
    import argparse

    from warpfiber.cli import parser

    def actions(p, where):
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                for choice in a._choices_actions:  # the subcommand's line in `warpfiber --help`
                    yield f"{where} {choice.dest}", choice
                for name, sub in a.choices.items():
                    yield from actions(sub, f"{where} {name}")
            elif not isinstance(a, argparse._HelpAction):
                yield f"{where} {'/'.join(a.option_strings) or a.dest}", a

    found = list(actions(parser(), "warpfiber"))
    assert len(found) > 40 and any(w == "warpfiber export --to" for w, _ in found)
    missing = [w for w, a in found if not a.help or a.help == argparse.SUPPRESS]
    assert not missing, f"arguments without help: {missing}"
    p = parser()
    commands = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction)).choices.values()
    for text in [p.format_help()] + [c.format_help() for c in commands]:
        assert "SPEC" not in text and "§" not in text  # names no document a user does not have


def test_version_is_the_installed_package_version(capsys):
    from importlib.metadata import version

    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.strip() == f"warpfiber {version('warpfiber')}"  # pyproject.toml's
