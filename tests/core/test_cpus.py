"""multiflex_core.cpus: the one CPU split of the RT loop's and the emulators' shells."""

from __future__ import annotations

import pytest

from multiflex_core.cpus import CpuSplit, cpus_from_spec, split_cpus
from multiflex_core.errors import ConfigError


def test_the_loop_takes_the_last_cpu_and_the_rest_is_for_everything_else() -> None:
    assert split_cpus({0, 1}) == CpuSplit(1, (0,))
    assert split_cpus([3, 1, 2]) == CpuSplit(3, (1, 2))
    assert split_cpus({0}) == CpuSplit(None, (0,))  # one CPU: no dedicated core
    assert split_cpus({0, 1, 2}, loop=0) == CpuSplit(0, (1, 2))
    assert split_cpus({4}, loop=4) == CpuSplit(4, ())
    with pytest.raises(ConfigError, match="CPU 5 is not available"):
        split_cpus({0, 1}, loop=5)
    with pytest.raises(ConfigError, match="no CPU"):
        split_cpus(set())


def test_emulator_spec_auto_keeps_off_the_loops_cpu() -> None:
    for allowed in ({0, 1}, {0, 1, 2, 3}, {2, 5}):
        auto = cpus_from_spec("auto", allowed)
        split = split_cpus(allowed)
        assert auto == split.others and split.loop not in auto  # the same rule, both shells
    assert cpus_from_spec(" AUTO ", {0}) is None  # nothing to keep off
    assert cpus_from_spec("all", {0, 1}) is None
    assert cpus_from_spec("1,0,1", {0, 1}) == (0, 1)
    assert cpus_from_spec("0", {0, 1}) == (0,)
    for bad, match in (
        ("x", "not a CPU list"),
        ("2", r"CPUs \[2\] not available"),
        (",", "not available"),
    ):
        with pytest.raises(ConfigError, match=match):
            cpus_from_spec(bad, {0, 1})
