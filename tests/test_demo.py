"""``skyscene demo`` (the README's first command) runs with no arguments and writes its outputs."""

import json

from experiments.cli import main


def test_demo_writes_summary_figures_and_scene(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["demo"]) == 0
    out = tmp_path / "skyscene-demo"
    for name in ("summary.txt", "interval/interval.json", "interval/figure2.png", "interval/figure3.png",
                 "scene/image.png", "scene/truth.json", "scene/truth.png"):
        assert (out / name).is_file(), name
    result = json.loads((out / "interval" / "interval.json").read_text())
    assert abs(result["methods"]["mcmc_slice"]["center_mean"] - 50.0) < 1.0
    assert "slice sampler" in capsys.readouterr().out
    assert not [p for p in out.rglob(".*")], "temporary files left behind"
