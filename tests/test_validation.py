"""Bad settings are reported one line per field: the field, the value given, what is allowed."""

from __future__ import annotations

import pytest

from dip_core.cli import build_parser
from dip_core.cli.train import build_config


def _error(*argv: str) -> str:
    args = build_parser().parse_args(["train", *argv])
    with pytest.raises(ValueError) as info:
        build_config(args)
    return str(info.value)


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["--steps", "-5"], "field 'total_steps' = -5: Input should be greater than or equal to 1"),
        (["--steps", "0"], "field 'total_steps' = 0: Input should be greater than or equal to 1"),
        (["--set", "sac.lr=abc"], "field 'sac.lr' = 'abc': Input should be a valid number"),
        (["--set", "dip.reward_every=50"], "field 'dip.reward_every' = 50: Input should be"),
        (["--set", "sac=3"], "field 'sac' = 3: a group of settings, not one value"),
        (["--set", "nonsense=1"], "field 'nonsense': unknown setting (allowed here: method, seed,"),
        (["--set", "sac.nonsense=1"], "field 'sac.nonsense': unknown setting (allowed here: lr,"),
        # a check of the whole config names its field itself (no dump of the whole input)
        (["--env", "NoSuchEnv-v0"], "env 'NoSuchEnv-v0': Environment `NoSuchEnv` doesn't exist"),
    ],
)
def test_each_bad_field_is_one_line(argv, expected):
    message = _error(*argv)
    assert message.startswith(f"invalid run config: {expected}")
    assert "\n" not in message and "pydantic" not in message and "http" not in message


def test_two_bad_fields_give_two_lines():
    lines = _error("--set", "sac.lr=abc", "--set", "env.max_steps=-1").splitlines()
    assert len(lines) == 2
    assert [line.split(":")[1].strip() for line in lines] == [
        "field 'env.max_steps' = -1",
        "field 'sac.lr' = 'abc'",
    ]
