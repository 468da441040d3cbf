"""Config files: --config FILE over WS/deepmvs.toml, flags over both, unknown keys fail."""

import json

from click.testing import CliRunner

from deepmvs_cli.cli.main import cli


def _neighbors(ws, *args):
    res = CliRunner().invoke(cli, [*args, "select", "-w", str(ws.root), "--json"])
    assert res.exit_code == 0, res.output
    return max(len(v["neighbors"]) for v in json.loads(res.stdout)["views"])


def test_precedence(posed_ws, tmp_path):  # noqa: F811
    assert _neighbors(posed_ws) == 2
    (posed_ws.root / "deepmvs.toml").write_text("[select]\nmax-neighbors = 1\n")
    assert _neighbors(posed_ws) == 1
    cfg = tmp_path / "c.toml"
    cfg.write_text("[select]\nmax_neighbors = 2\n")
    assert _neighbors(posed_ws, "--config", str(cfg)) == 2
    res = CliRunner().invoke(
        cli, ["--config", str(cfg), "select", "-w", str(posed_ws.root), "--max-neighbors", "1", "--json"]
    )
    assert max(len(v["neighbors"]) for v in json.loads(res.stdout)["views"]) == 1


def test_unknown_key_is_an_error(posed_ws, tmp_path):  # noqa: F811
    cfg = tmp_path / "c.toml"
    cfg.write_text("[select]\nmax-neighbours = 3\n")
    res = CliRunner().invoke(cli, ["--config", str(cfg), "select", "-w", str(posed_ws.root)])
    assert res.exit_code == 2 and "no option 'max-neighbours'" in res.stderr
    cfg.write_text("[select\n")
    res = CliRunner().invoke(cli, ["--config", str(cfg), "select", "-w", str(posed_ws.root)])
    assert res.exit_code == 2 and "cannot read config file" in res.stderr
