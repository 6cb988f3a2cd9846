"""`expres pretrain` and `expres eval` on the command line: registered, an unknown task refused."""

from expres.clients.cli import build_parser, main


def test_policy_commands_are_registered():
    parser = build_parser()
    assert callable(parser.parse_args(["pretrain", "--out", "x"]).func)
    args = parser.parse_args(
        ["eval", "--task", "all", "--domain", "target", "--episodes", "3", "--seed", "7", "--json"]
    )
    assert args.episodes == 3 and args.seed == 7 and args.json
    assert callable(parser.parse_args(["bench", "policy", "--json"]).func)


def test_eval_rejects_an_unknown_task(capsys):
    assert main(["eval", "--task", "juggle", "--episodes", "1"]) == 2
    assert "juggle" in capsys.readouterr().err
