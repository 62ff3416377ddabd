"""Identification pipeline and the identify command, on bags written from the plant."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from evie_estimator.errors import DataTooShortError, IdentificationError
from evie_estimator.identification.cli import main
from evie_estimator.identification.pipeline import identify
from evie_estimator.identification.records import (
    DEFAULT_K_THRUST,
    Record,
    read_bag,
    records_from_arrays,
    resample,
    split_holdout,
)
from evie_model.lifted import OUTPUTS
from evie_model.model_file import load_model

DT = 0.01


def plant_run(duration: float, seed: int, volts=(9.0, 15.0), push=(1.0, 5.0),
              rate_hz: float = 100.0, push_every: float = 2.0) -> dict:
    """The simulator's plant under random voltage levels, dither and alternating pushes,
    sample-indexed as /evie/truth (docs/conventions.md; beta = 0.9, as evie_bringup's
    excitation scenario), with the commands that drove it (command k acts after t_k)."""
    from evie_model.plant_params import PlantParams
    from evie_sim_node.open_loop import alternating_pushes, random_level_voltage, simulate_scenario

    rng = np.random.default_rng(seed)
    dt = 1.0 / rate_hz
    v = random_level_voltage(int(round(duration * rate_hz)) + 1, dt, volts, (0.4, 2.5), 0.15,
                             rng)
    ext = alternating_pushes(duration, rng, toward=push, away=(push[0], min(push[1], 3.5)),
                             every=push_every)
    params = PlantParams(net_weight=0.315)
    run = simulate_scenario(params, dt, duration, v, ext, seed=seed, x0=(2.7e-3, 0.0))
    applied = np.asarray(run["voltage"])  # over [t_(k-1), t_k), as /evie/truth reports it
    command = np.append(applied[1:], applied[-1])  # command k acts over [t_k, t_k+1)
    return {"t": run["t"], "command": command, "pump_voltage": applied,
            **{name: run[name] for name in ("height", "velocity", "ground_force",
                                            "drag_force", "external_force")}}


def write_bag(path: Path, run: dict, *, drop: slice | None = None, pump: bool = True) -> Path:
    """A rosbag2 MCAP bag of /evie/truth and /evie/pump_cmd (command k stamped t_k)."""
    from mcap_ros2._dynamic import serialize_dynamic

    from evie_bag import BagWriter, QosProfile, message_definition

    def encoder(type_name):
        return serialize_dynamic(type_name, message_definition(type_name))[type_name]

    truth_enc = encoder("evie_msgs/msg/SimTruth")
    pump_enc = encoder("evie_msgs/msg/PumpCommand")
    keep = np.ones(len(run["t"]), bool)
    if drop is not None:
        keep[drop] = False
    with BagWriter(path) as w:
        w.add_topic("/evie/truth", "evie_msgs/msg/SimTruth", [QosProfile()])
        if pump:
            w.add_topic("/evie/pump_cmd", "evie_msgs/msg/PumpCommand", [QosProfile()])
        for k, t in enumerate(run["t"]):
            ns = int(round(t * 1e9))
            stamp = {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}
            if keep[k]:
                msg = {"header": {"stamp": stamp, "frame_id": ""},
                       **{name: float(run[name][k]) for name in OUTPUTS},
                       "jet_force": DEFAULT_K_THRUST * float(run["pump_voltage"][k]) ** 2,
                       "external_force": float(run["external_force"][k]),
                       "contact_force": 0.0, "net_weight": 0.315,
                       "pump_voltage": float(run["pump_voltage"][k])}
                w.write("/evie/truth", bytes(truth_enc(msg)), ns)
            if pump:
                cmd = {"header": {"stamp": stamp, "frame_id": ""},
                       "voltage": float(run["command"][k]), "height_setpoint": float("nan")}
                w.write("/evie/pump_cmd", bytes(pump_enc(cmd)), ns + 1000)
    return path


@pytest.fixture(scope="module")
def wide_run():
    return plant_run(60.0, seed=5)


@pytest.fixture(scope="module")
def wide_bag(tmp_path_factory, wide_run):
    return write_bag(tmp_path_factory.mktemp("bags") / "wide.mcap", wide_run)


class TestAlignment:
    def test_inputs_are_those_in_effect_before_each_sample(self, wide_bag, wide_run):
        (rec,) = read_bag(wide_bag)
        n = len(wide_run["t"])
        assert len(rec) == n - 1  # the first sample has no command before it
        np.testing.assert_allclose(rec.t, wide_run["t"][1:], atol=1e-9)
        # Command k (stamped t_k) drives [t_k, t_k+1): it is the thrust input of sample k+1.
        np.testing.assert_allclose(rec.u[:, 0], DEFAULT_K_THRUST * wide_run["command"][:-1] ** 2)
        np.testing.assert_allclose(rec.u[:, 1], wide_run["external_force"][1:])
        np.testing.assert_allclose(rec.y[:, 2], wide_run["ground_force"][1:])

    def test_the_applied_voltage_agrees_with_commands(self, wide_bag):
        (cmd,) = read_bag(wide_bag)
        (applied,) = read_bag(wide_bag, voltage_from="applied")
        # the truth also knows the voltage of sample 0 (the one in effect before the start)
        np.testing.assert_allclose(applied.u[1:], cmd.u, atol=1e-12)

    def test_gap_splits_the_record(self, tmp_path, wide_run):
        bag = write_bag(tmp_path / "gap.mcap", wide_run, drop=slice(1000, 1010))
        recs = read_bag(bag)
        assert [r.name for r in recs] == ["gap.mcap[0]", "gap.mcap[1]"]
        assert recs[0].t[-1] < 9.995 and recs[1].t[0] > 10.095
        assert all(np.all(np.diff(r.t) < 0.0101) for r in recs)

    def test_missing_pump_topic_is_named(self, tmp_path, wide_run):
        from evie_bag import TopicNotFoundError

        bag = write_bag(tmp_path / "nopump.mcap", wide_run, pump=False)
        with pytest.raises(TopicNotFoundError, match="/evie/pump_cmd"):
            read_bag(bag)
        (rec,) = read_bag(bag, voltage_from="applied")
        assert len(rec) == len(wide_run["t"])

    def test_bad_arrays(self):
        t = np.arange(10) * DT
        with pytest.raises(IdentificationError, match="do not increase"):
            records_from_arrays(t[::-1], np.ones(10), np.zeros(10), np.zeros((10, 4)))
        with pytest.raises(IdentificationError, match="must be"):
            records_from_arrays(t, np.ones(9), np.zeros(10), np.zeros((10, 4)))
        with pytest.raises(IdentificationError, match="k_thrust"):
            records_from_arrays(t, np.ones(10), np.zeros(10), np.zeros((10, 4)), k_thrust=0)


class TestOneAlignment:
    def test_the_streaming_observer_reproduces_identifys_own_observer_fit(self, wide_bag,
                                                                           wide_run):
        """The observer runtime fed the bag's messages one by one (commands stamped with the
        sample they answer, the truth's force stamped with its sample, true h and w) gives
        exactly the observer fit identify reports: both use evie_model.timebase, so no
        module can shift inputs by itself without this failing."""
        from evie_estimator.observers.factory import make_observer
        from evie_estimator.observers.runtime import ObserverRuntime, RuntimeConfig
        from evie_model.linsys import nrmse_fit

        # The default form (the dictionary-lifted one) validated on the last quarter; the
        # bag has no /evie/state, so identify's observer is fed the true h, w, as here.
        ident = identify(read_bag(wide_bag), holdout=0.25)
        (val,) = ident.validation
        rt = ObserverRuntime(make_observer(ident.model), RuntimeConfig(
            height_range=(-1.0, 1.0), velocity_range=(-10.0, 10.0), stamp_jump=10.0),
            external="sample")
        stamps = np.round(wide_run["t"] * 1e9).astype(np.int64)
        first = int(np.searchsorted(stamps, round(val.t[0] * 1e9)))
        X = []
        for k in range(first, len(stamps)):
            t = int(stamps[k])
            rt.add_pump_voltage(int(stamps[k - 1]), wide_run["command"][k - 1], t)
            rt.add_external_force(t, wide_run["external_force"][k], t)
            rt.add_measurement(t, wide_run["height"][k], wide_run["velocity"][k], t, 0)
            (est,) = rt.poll(t, 0)
            X.append(est.X)
        fit = nrmse_fit(val.y, np.array(X))
        for i, name in enumerate(OUTPUTS):
            assert fit[i] == pytest.approx(ident.model.fit[f"observer/{name}"], abs=1e-9), name


class TestResample:
    def fine(self) -> Record:
        t = np.arange(2001) * 0.005  # 200 Hz
        y = np.column_stack([np.sin(2 * np.pi * 0.5 * t + p) for p in range(4)])
        u = np.column_stack([np.repeat(np.arange(1001.0), 2)[1:], np.zeros(2001)])
        return Record(t, u, y, "fine", np.ones(2001))

    def test_integer_ratio_decimates(self):
        fine = self.fine()
        coarse = resample(fine, DT)
        np.testing.assert_allclose(coarse.t, fine.t[::2])
        # Inputs: mean of the two fine inputs in effect over each coarse interval.
        np.testing.assert_allclose(coarse.u[1:, 0], 0.5 * (fine.u[1::2, 0] + fine.u[2::2, 0]))
        # Outputs: a 0.5 Hz sine passes the anti-alias filter unchanged.
        np.testing.assert_allclose(coarse.y[50:-50], fine.y[::2][50:-50], atol=1e-3)

    def test_same_rate_is_untouched_and_other_ratios_interpolate(self):
        fine = self.fine()
        assert resample(fine, 0.005) is fine
        odd = resample(fine, 0.0075)
        np.testing.assert_allclose(np.diff(odd.t), 0.0075)
        np.testing.assert_allclose(odd.y[:, 0], np.sin(np.pi * odd.t), atol=1e-3)
        with pytest.raises(IdentificationError, match="dt must be > 0"):
            resample(fine, 0.0)

    def test_holdout(self):
        fine = self.fine()
        est, val = split_holdout([fine], 0.25)
        assert len(est[0]) + len(val[0]) == len(fine) and len(val[0]) == 500
        assert val[0].name == "fine (held out)"
        with pytest.raises(IdentificationError, match="holdout"):
            split_holdout([fine], 1.0)


class TestIdentify:
    def test_narrow_region_observer_fit(self):
        # Within about 1.3..3.6 mm the ground force is close enough to linear for the
        # lifted observer to recover it to 90 %; drag (squeeze film ~ 1/h^3) stays harder.
        est = plant_run(120.0, seed=1, volts=(11.5, 12.5), push=(0.1, 0.5), push_every=4.0)
        val = plant_run(60.0, seed=2, volts=(11.5, 12.5), push=(0.1, 0.5), push_every=4.0)

        def recs(run):
            return records_from_arrays(run["t"], run["pump_voltage"], run["external_force"],
                                       np.column_stack([run[k] for k in OUTPUTS]))

        ident = identify(recs(est), validation=recs(val), horizon=20)
        assert ident.exact_fit["observer/ground_force"] >= 90.0
        assert ident.exact_fit["observer/height"] >= 90.0
        assert ident.exact_fit["observer/drag_force"] >= 55.0
        assert ident.paper_fit["observer/ground_force"] >= 88.0

    def test_wide_excitation_figures(self, wide_bag):
        ident = identify(read_bag(wide_bag))
        fit = ident.model.fit
        assert set(fit) >= {f"{k}/{o}" for k in ("one_step", "horizon", "observer")
                            for o in OUTPUTS}
        assert {f"observer_{k}/{o}" for k in ("rms", "p95") for o in OUTPUTS} <= set(fit)
        assert {f"paper/observer/{o}" for o in OUTPUTS} <= set(fit)
        # What a linear lifted model does over 0.3..9 mm (see the report's note on Fg/Fd).
        assert fit["observer/height"] >= 95.0 and fit["one_step/ground_force"] >= 85.0
        assert fit["observer/ground_force"] >= 55.0 and fit["observer/drag_force"] >= 20.0
        src = ident.model.source
        assert src["input_delay"] == 1 and src["k_thrust"] == DEFAULT_K_THRUST
        lo, hi = src["operating_region"]["height"]
        assert 0.0 < lo < 2e-3 < hi < 0.02
        # Cross-validated: every sample is held out once, the model is fitted on all.
        assert src["samples"]["validation"] == src["samples"]["estimation"] \
            == len(read_bag(wide_bag)[0])
        assert src["validation"] == {"scheme": "5-fold blocked", "folds": 5,
                                     "observer_fed": "true h, w", "horizon_s": 1.0}

    def test_too_short(self, wide_run):
        part = slice(90, 130)  # 0.4 s around the first push
        short = records_from_arrays(wide_run["t"][part], wide_run["pump_voltage"][part],
                                    wide_run["external_force"][part],
                                    np.column_stack([wide_run[k][part] for k in OUTPUTS]))
        with pytest.raises(DataTooShortError):
            identify(short)


class TestCommand:
    def test_writes_model_and_report(self, wide_bag, tmp_path, capsys):
        out = tmp_path / "model.yaml"
        assert main([str(wide_bag), "-o", str(out), "--plot", str(tmp_path / "plots")]) == 0
        text = capsys.readouterr().out
        for part in ("exact (D)", "paper (D = 0)", "observer", "singular values",
                     "eigenvalues of Al", "cond(C)", "model written to"):
            assert part in text
        model = load_model(out)
        assert model.feedthrough and model.outputs == OUTPUTS
        assert model.source["command"].startswith("ros2 run evie_estimator identify ")
        assert sorted(p.name for p in (tmp_path / "plots").iterdir()) == [
            "eigenvalues.png", "observer.png", "simulation.png", "singular_values.png"]

    def test_paper_form_and_validation_bag(self, wide_bag, tmp_path, capsys):
        out = tmp_path / "paper.yaml"
        assert main([str(wide_bag), "-o", str(out), "--no-feedthrough",
                     "--validate", str(wide_bag)]) == 0
        model = load_model(out)
        assert not model.feedthrough and np.all(model.D == 0)
        assert "feedthrough/observer/ground_force" in model.fit
        assert model.source["validation_bags"] == [str(wide_bag)]

    @pytest.mark.parametrize(("args", "message"), [
        (["missing.mcap"], "does not exist"),
        (["{bag}", "--order", "3"], "C must be square"),
        (["{bag}", "--holdout", "1.5"], "holdout fraction"),
        (["{bag}", "--dt", "-1"], "dt must be > 0"),
    ])
    def test_bad_input_is_one_line_and_exit_2(self, wide_bag, tmp_path, capsys, args,
                                              message):
        argv = [a.format(bag=wide_bag) for a in args] + ["-o", str(tmp_path / "m.yaml")]
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("identify: ") and message in err[0]
        assert not (tmp_path / "m.yaml").exists()
