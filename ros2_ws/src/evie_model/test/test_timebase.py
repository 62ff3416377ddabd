"""The one alignment rule: which input belongs to which sample, for arrays and for streams."""

from __future__ import annotations

import numpy as np
import pytest

from evie_model.timebase import InputHold, inputs_into_samples

DT_NS = 10_000_000


class TestInputHold:
    def test_command_acts_after_its_stamp_a_sample_value_at_it(self):
        cmd = InputHold("command", initial=-1.0)
        smp = InputHold("sample", initial=-1.0)
        for hold in (cmd, smp):
            assert hold.value_at(5) == -1.0
            assert hold.push(10, 1.0) and hold.push(20, 2.0)
            assert not hold.push(15, 9.0)  # older than the newest: refused
        assert [smp.value_at(t) for t in (9, 10, 15, 20, 99)] == [-1.0, 1.0, 1.0, 2.0, 2.0]
        assert [cmd.value_at(t) for t in (9, 10, 15, 20, 21)] == [-1.0, -1.0, 1.0, 1.0, 2.0]

    def test_covers_says_when_a_samples_input_is_final(self):
        cmd = InputHold("command")
        smp = InputHold("sample")
        assert cmd.covers(0, None)  # the first sample takes the initial value
        assert not smp.covers(0, None)
        cmd.push(DT_NS, 12.0)  # answers sample 1
        smp.push(DT_NS, 1.0)  # the force of sample 1
        assert cmd.covers(2 * DT_NS, DT_NS) and not cmd.covers(3 * DT_NS, 2 * DT_NS)
        assert smp.covers(DT_NS, 0) and not smp.covers(2 * DT_NS, DT_NS)

    def test_forgets_old_history_but_keeps_recent_lookups(self):
        h = InputHold("sample", keep_ns=1000)
        for t in range(0, 100_000, 10):
            h.push(t, float(t))
        assert h.count < 200
        assert h.value_at(99_995) == 99_990.0 and h.value_at(99_000) == 99_000.0

    def test_unknown_kind(self):
        with pytest.raises(ValueError, match="command, sample"):
            InputHold("after")


@pytest.mark.parametrize("kind", ["command", "sample"])
def test_arrays_and_stream_follow_the_same_rule(kind):
    """inputs_into_samples on whole arrays equals InputHold fed value by value, on jittered
    stamps that fall before, on and between samples."""
    rng = np.random.default_rng(4)
    samples = np.arange(200) * DT_NS
    stamps = np.sort(rng.choice(np.arange(-5, 200) * DT_NS, 150, replace=False)
                     + rng.choice([0, 0, DT_NS // 3], 150))
    values = rng.normal(size=150)
    batch = inputs_into_samples(samples, stamps, values, kind, initial=np.nan)
    hold = InputHold(kind, initial=np.nan)
    for s, v in zip(stamps, values, strict=True):
        hold.push(int(s), float(v))
    stream = np.array([hold.value_at(int(t)) for t in samples])
    np.testing.assert_array_equal(batch, stream)
    # a command stamped at a sample is the next sample's input; a sample value its own
    k = int(np.flatnonzero(np.isin(stamps, samples))[5])
    j = int(stamps[k] // DT_NS)
    if kind == "command":
        assert batch[j + 1] == values[k] and batch[j] != values[k]
    else:
        assert batch[j] == values[k]


def test_arrays_unsorted_stamps_and_initial():
    out = inputs_into_samples([0, 10, 20, 30], [25, 5, 15], [3.0, 1.0, 2.0], "command",
                              initial=-1.0)
    np.testing.assert_array_equal(out, [-1.0, 1.0, 2.0, 3.0])
