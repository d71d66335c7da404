"""``feedvib shaper`` and ``feedvib sim``: output, plots, help and one-line errors."""

from __future__ import annotations

import json

import pytest

from feedvib.cli import main
from feedvib.control.policies import COMPARE_METHODS


def run(capsys, *argv: str) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exc:
        main(list(argv))
        raise SystemExit(0)
    out, err = capsys.readouterr()
    return exc.value.code or 0, out, err


def test_shaper_json_published_values(capsys):
    code, out, _ = run(capsys, "shaper", "--type", "zv", "--freq", "40", "--damping", "0.1",
                       "--json")
    data = json.loads(out)
    assert code == 0
    assert data["amplitudes"] == pytest.approx([0.578, 0.422], abs=5e-4)
    assert data["times_s"] == pytest.approx([0.0, 0.01256], abs=5e-6)


def test_shaper_plot_is_a_png(capsys, tmp_path):
    path = tmp_path / "zvd.png"
    code, _, err = run(capsys, "shaper", "--type", "zvd", "--freq", "12", "--damping", "0.02",
                       "--plot", str(path))
    assert code == 0 and "ZVD" in err
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("argv, words", [
    (["shaper", "--freq", "-5"], "positive"),
    (["shaper", "--freq", "10", "--damping", "1.0"], "damping"),
    (["shaper", "--type", "zvddd", "--freq", "10"], "unknown shaper type"),
    (["sim", "move", "--distance", "50", "--method", "pid"], "unknown method"),
    (["sim", "move", "--distance", "0"], "non-zero"),
    (["sim", "move", "--distance", "600"], "does not fit"),
    (["sim", "compare", "--moves", "0"], "--moves"),
])
def test_bad_input_exits_2_with_one_line(capsys, argv, words):
    code, out, err = run(capsys, *argv)
    assert code == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and words in lines[0]


def test_malformed_rig_toml(capsys, tmp_path):
    rig = tmp_path / "bad.toml"
    rig.write_text("[axis\ntau_v_s = 0.008\n")
    code, _, err = run(capsys, "sim", "move", "--distance", "50", "--rig", str(rig))
    assert code == 2 and len(err.strip().splitlines()) == 1 and "not valid TOML" in err
    rig.write_text("[[modes]]\nfreq_hz = -12.0\n")
    code, _, err = run(capsys, "sim", "compare", "--moves", "1", "--rig", str(rig))
    assert code == 2 and len(err.strip().splitlines()) == 1 and "freq_hz" in err


@pytest.mark.parametrize("argv", [["shaper"], ["sim"], ["sim", "move"], ["sim", "compare"]])
def test_help_has_an_example(capsys, argv):
    code, out, _ = run(capsys, *argv, "--help")
    assert code == 0 and "Example:" in out


def test_sim_move_json_and_plot(capsys, tmp_path):
    path = tmp_path / "move.png"
    code, out, _ = run(capsys, "sim", "move", "--distance", "-80", "--method", "mzv", "--json",
                       "--plot", str(path))
    data = json.loads(out)
    assert code == 0 and data["method"] == "mzv" and data["success"] is True
    assert data["distance_mm"] == pytest.approx(-80.0)
    assert abs(data["final_error_mm"]) < 0.8
    assert path.read_bytes()[:4] == b"\x89PNG"


def test_sim_compare_json(capsys):
    code, out, err = run(capsys, "sim", "compare", "--moves", "2", "--seed", "3", "--json")
    data = json.loads(out)
    assert code == 0 and len(data["moves"]) == 2
    assert set(data["methods"]) == set(COMPARE_METHODS)
    assert data["methods"]["optimal"]["settling_ratio_median"] == pytest.approx(1.0)
    assert data["methods"]["optimal"]["success_rate"] == 1.0
    assert data["methods"]["zv"]["settling_ratio_median"] >= 1.0
