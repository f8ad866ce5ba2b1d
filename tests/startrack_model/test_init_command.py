"""`startrack init` writes a loadable, seed-deterministic checkpoint; a bad preset is one line and exit 2."""

from click.testing import CliRunner

from runtime.cli.main import main
from runtime.core.regular_files import file_sha256
from runtime.tracking.model_config import PRESETS
from startrack_model.checkpoint import load_checkpoint


def test_writes_a_loadable_deterministic_checkpoint(tmp_path):
    runner = CliRunner()
    outs = []
    for name, seed in (("a.pt", 7), ("b.pt", 7), ("c.pt", 8)):
        r = runner.invoke(main, ["init", "--config", "tiny", "--out", str(tmp_path / name), "--seed", str(seed)])
        assert r.exit_code == 0, r.output
        outs.append(file_sha256(tmp_path / name))
    assert outs[0] == outs[1] != outs[2]
    model, cfg, digest = load_checkpoint(tmp_path / "a.pt")
    assert cfg == PRESETS["tiny"] and digest == outs[0] and model.config == cfg


def test_unknown_preset_is_one_line_and_exit_2(tmp_path):
    r = CliRunner().invoke(main, ["init", "--config", "huge", "--out", str(tmp_path / "x.pt")])
    assert r.exit_code == 2
    assert r.stderr.count("\n") == 1 and "huge" in r.stderr and "Traceback" not in r.output
    assert not (tmp_path / "x.pt").exists()
