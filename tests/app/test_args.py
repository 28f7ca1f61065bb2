import argparse

import pytest

from app.commands._args import run_range


def test_run_range_is_inclusive_and_names_a_bad_value():
    assert run_range("0-19") == list(range(20))
    assert run_range("7") == [7]
    assert run_range("3-3") == [3]
    for bad, message in [("9-3", "ends before it starts"), ("a-2", "integer, got 'a'"),
                         ("-1", "integer, got ''")]:
        with pytest.raises(argparse.ArgumentTypeError, match=message):
            run_range(bad)
