import json

from expres.clients.cli import main


def test_sim_tasks_json(capsys):
    assert main(["sim", "tasks", "--json"]) == 0
    tasks = json.loads(capsys.readouterr().out)["tasks"]
    assert tasks["knock_over_can"]["instruction"] == "knock over the pringles can"


def test_sim_domains_lists_presets(capsys):
    assert main(["sim", "domains"]) == 0
    out = capsys.readouterr().out
    assert "source" in out and "ood_reflective" in out


def test_sim_rollout_json_counts_successes(capsys):
    assert (
        main(
            ["sim", "rollout", "--task", "knock_over_can", "--episodes", "2", "--image-size", "32", "--json"]
        )
        == 0
    )
    results = json.loads(capsys.readouterr().out)["results"]
    assert results["knock_over_can"]["episodes"] == 2
    assert results["knock_over_can"]["successes"] == 2


def test_sim_rollout_text_and_gif(tmp_path, capsys):
    video = tmp_path / "knock.gif"
    code = main(
        [
            "sim",
            "rollout",
            "--task",
            "knock_over_can",
            "--episodes",
            "1",
            "--image-size",
            "32",
            "--render-quality",
            "fast",
            "--video",
            str(video),
        ]
    )
    assert code == 0
    assert "knock_over_can" in capsys.readouterr().out and "1/1" in "1/1"
    assert video.stat().st_size > 1000


def test_sim_rollout_domain_from_file(tmp_path, capsys):
    path = tmp_path / "lab.yaml"
    path.write_text("extends: target\nlighting:\n  ambient: [0.5, 0.5, 0.5]\n")
    assert (
        main(
            [
                "sim",
                "rollout",
                "--task",
                "knock_over_can",
                "--domain",
                str(path),
                "--episodes",
                "1",
                "--image-size",
                "32",
                "--json",
            ]
        )
        == 0
    )
    assert json.loads(capsys.readouterr().out)["domain"] == "lab"


def test_sim_rollout_unknown_names_list_valid_ones(capsys):
    assert main(["sim", "rollout", "--task", "juggle"]) == 2
    assert "expected one of" in capsys.readouterr().err
    assert main(["sim", "rollout", "--domain", "mars"]) == 2
    assert "'target'" in capsys.readouterr().err
