import json

from app.cli import main


def test_bench_posterior_and_select_write_json(tmp_path, capsys):
    for name, keys in (("posterior", {"resample_s", "resample_cpu_s", "ess", "ess_per_s",
                                      "acceptance"}),
                       ("select", {"random_s", "qbd_s", "ebc_s", "ebc_over_qbd"})):
        assert main(["bench", name, "--json", "--domains", "mountain_car", "--answers", "3",
                     "--repeats", "1", "--out", str(tmp_path)]) == 0
        printed = json.loads(capsys.readouterr().out)
        assert set(printed) == {"mountain_car"} and keys <= set(printed["mountain_car"])
        assert json.loads((tmp_path / f"{name}.json").read_text()) == printed
        assert all(v > 0 for k, v in printed["mountain_car"].items() if k in keys)
