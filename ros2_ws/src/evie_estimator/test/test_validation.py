"""Validation like deployment: folds, the array-pass observer, stable fits, the dictionary
search and the data verdict (no ROS)."""

from __future__ import annotations

import numpy as np
import pytest

from evie_estimator.errors import (
    DataTooLongError,
    DataTooShortError,
    UnstableModelError,
    WeakModelError,
)
from evie_estimator.identification import dictionary_search
from evie_estimator.identification.data_verdict import ENOUGH_SECONDS, coverage, verdict
from evie_estimator.identification.dictionary_fit import (
    STABLE_RADIUS,
    dictionary_for,
    identify_dictionary,
    project_stable,
    solve_scaled,
    spectral_radius,
)
from evie_estimator.identification.dictionary_search import (
    N_RBF_GRID,
    RIDGE_GRID,
    coarse_cells,
    search_dictionary,
)
from evie_estimator.identification.fold_sums import fold_sums
from evie_estimator.identification.gates import check_finite, check_stability, check_weak
from evie_estimator.identification.pipeline import MAX_SAMPLES, identify
from evie_estimator.identification.records import Record, records_from_arrays
from evie_estimator.identification.report import format_report
from evie_estimator.identification.validation import (
    SPREAD_LIMIT,
    Fold,
    cross_validate,
    evaluate,
    make_folds,
)
from evie_estimator.observers.dictionary_observer import DictionaryObserver
from evie_estimator.observers.lifted_observer import filter_record
from evie_model.lifted import INPUTS, OUTPUTS

DT = 0.01


def excitation(duration: float, seed: int, volts=(9.0, 15.0), every: float = 2.0,
               x0: float = 2.7e-3) -> Record:
    """The simulator's plant (beta 0.9 at 12 V) under random voltage levels, dither and
    alternating pushes, with the sensors' noisy height and velocity as ``measured``."""
    from evie_model.plant_params import PlantParams
    from evie_sim_node.open_loop import alternating_pushes, random_level_voltage, simulate_scenario

    rng = np.random.default_rng(seed)
    v = random_level_voltage(int(round(duration / DT)) + 1, DT, volts, (0.4, 2.5), 0.15, rng)
    ext = alternating_pushes(duration, rng, every=every)
    run = simulate_scenario(PlantParams(net_weight=0.315), DT, duration, v, ext, seed=seed,
                            x0=(x0, 0.0))
    y = np.column_stack([run[name] for name in OUTPUTS])
    meas = np.column_stack([run["meas_height"], run["meas_velocity"]])
    (rec,) = records_from_arrays(run["t"], run["voltage"], run["external_force"], y,
                                 measured=meas, name=f"run{seed}")
    return rec


@pytest.fixture(scope="module")
def short():
    return excitation(40.0, seed=11, volts=(8.0, 12.0))


class TestFolds:
    def test_one_record_is_cut_in_blocks_each_sample_held_out_once(self, short):
        folds = make_folds([short], 5)
        assert len(folds) == 5
        held = np.concatenate([r.t for f in folds for r in f.test])
        np.testing.assert_array_equal(np.sort(held), short.t)
        for f in folds:  # the training parts are the rest, never the held-out block
            train = np.concatenate([r.t for r in f.train])
            assert not np.intersect1d(train, np.concatenate([r.t for r in f.test])).size
            assert len(train) + sum(len(r) for r in f.test) == len(short)

    def test_many_records_are_held_out_whole(self, short):
        recs = [short.part(600 * i, 600 * (i + 1), f"#{i}") for i in range(6)]
        folds = make_folds(recs, 5)
        assert len(folds) == 5
        names = sorted(r.name for f in folds for r in f.test)
        assert names == sorted(r.name for r in recs)  # each record held out exactly once
        for f in folds:
            assert {r.name for r in f.train}.isdisjoint({r.name for r in f.test})

    def test_too_short_is_refused(self, short):
        with pytest.raises(DataTooShortError, match="cannot make 2 validation folds"):
            make_folds([short.part(0, 30, "")], 5)


class TestArrayObserver:
    def test_the_array_pass_is_the_sample_by_sample_update(self, short):
        model = identify_dictionary([short], dt=DT, n_rbf=6)
        lo, hi = model.dictionary.height_range
        Ym = short.measured.copy()
        Ym[100:110, 0] = hi + 1e-3  # out of the dictionary's range: clamped and counted
        a, b = DictionaryObserver(model), DictionaryObserver(model)
        Xa, nua = a.run(Ym, short.u)
        Xb, nub = filter_record(b, Ym, short.u)
        np.testing.assert_allclose(Xa, Xb, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(nua, nub, rtol=1e-9, atol=1e-15)
        assert a.out_of_range_count == b.out_of_range_count == 10
        # ... and it leaves the filter where the sample loop does.
        np.testing.assert_allclose(a.update(Ym[0], short.u[0]), b.update(Ym[0], short.u[0]),
                                   rtol=1e-9, atol=1e-12)


class TestStability:
    def test_projection_moves_only_what_is_outside(self):
        rng = np.random.default_rng(1)
        V = rng.standard_normal((4, 4))
        lam = np.array([1.3, 0.5, 0.9 + 0.6j, 0.9 - 0.6j])  # 1.3 and |0.9+0.6j| = 1.08 out
        J = np.array([[1.3, 0, 0, 0], [0, 0.5, 0, 0], [0, 0, 0.9, -0.6], [0, 0, 0.6, 0.9]])
        A = V @ J @ np.linalg.inv(V)
        As = project_stable(A, 0.99)
        got = np.sort_complex(np.linalg.eigvals(As))
        want = np.sort_complex(np.array([0.99, 0.5, *(0.99 * lam[2:] / abs(lam[2]))]))
        np.testing.assert_allclose(got, want, atol=1e-9)
        stable = 0.5 * A / spectral_radius(A)
        np.testing.assert_allclose(project_stable(stable, 0.99), stable, atol=1e-12)

    def test_a_stabilised_fit_refits_the_inputs(self):
        """With Al projected, the input columns are the ridge least squares given Al."""
        rng = np.random.default_rng(2)
        N, n, r = 500, 3, 2
        Z = rng.standard_normal((N, n + r))
        Y = Z @ rng.standard_normal((n + r, n)) * 2.0  # an unstable map
        ones = (np.ones(n + r), np.ones(n))
        W, rho = solve_scaled(Z.T @ Z, Z.T @ Y, N, 0.0, n, ones, radius=0.9)
        assert rho > 1.0 and spectral_radius(W[:, :n]) == pytest.approx(0.9)
        Wr = np.linalg.lstsq(Z[:, n:], Y - Z[:, :n] @ W[:, :n].T, rcond=None)[0].T
        np.testing.assert_allclose(W[:, n:], Wr, rtol=1e-9)

    def test_many_rbfs_on_short_data_are_stabilised_and_said(self):
        short = excitation(40.0, seed=13, volts=(8.0, 12.0))
        raw = identify_dictionary([short], dt=DT, n_rbf=16, ridge=1e-6, radius=None)
        fixed = identify_dictionary([short], dt=DT, n_rbf=16, ridge=1e-6)
        assert spectral_radius(raw.Al) > 1.0  # the least squares alone is unstable here
        assert fixed.source["stabilised"] and fixed.source["rho_fit"] == pytest.approx(
            spectral_radius(raw.Al))
        assert spectral_radius(fixed.Al) == pytest.approx(STABLE_RADIUS, abs=1e-6)
        models = {"dictionary": raw}
        with pytest.raises(UnstableModelError, match=r"refused: the dictionary form's Al "
                                                     r"has spectral radius \d\.\d+ >= 1"):
            check_stability(models, "dictionary", allow_unstable=False)
        (line,) = check_stability(models, "dictionary", allow_unstable=True)
        assert line.startswith("unstable: the dictionary form") and "--allow-unstable" in line
        (line,) = check_stability({"dictionary": fixed}, "dictionary", allow_unstable=False)
        assert line.startswith("stabilised: ")


class TestSearch:
    @pytest.mark.parametrize("shared", [True, False])
    def test_a_fold_model_is_identify_dictionary_on_the_fold(self, short, shared):
        """The normal equations reused across ridges give the per-fold fit (to rounding),
        whether the folds' sums come from one pass over the record (their spans) or from
        each fold's training parts."""
        folds = make_folds([short, short.part(100, 2100, " (b)")], 5)
        assert all(f.spans for f in folds)
        if not shared:
            folds = [Fold(f.train, f.test) for f in folds]
        d = dictionary_for([short], 6)
        sums = fold_sums(d, [short, short.part(100, 2100, " (b)")], folds, INPUTS)
        for k in (0, 2, 4):
            for ridge in (1e-6, 1e-2):
                got, _ = sums[k].model(d, ridge, DT, INPUTS)
                want = identify_dictionary(list(folds[k].train), dt=DT, dictionary=d,
                                           ridge=ridge)
                for key in ("Al", "D", "E", "x0", "u0", "v0", "Q", "R_height", "R_velocity"):
                    w = getattr(want, key)  # to rounding of the ill-posed ridge 1e-6 fit
                    np.testing.assert_allclose(getattr(got, key), w, rtol=0, err_msg=key,
                                               atol=1e-7 * np.max(np.abs(w)))

    def test_the_choice_is_the_best_stable_candidate(self, short):
        folds = make_folds([short], 5)
        s = search_dictionary([short], folds, dt=DT, n_rbfs=(4, 16), ridges=(1e-6, 1e-2))
        assert len(s.candidates) == 4 and s.fed == "measured"
        stable = [c for c in s.candidates if not c.error and not c.stabilised]
        agree = [c for c in stable if c.spread is not None and c.agrees]
        # The best stable candidate whose fold models agree; those above it disagree.
        assert s.chosen is max(agree or stable, key=lambda c: c.score)
        above = [c for c in stable if c.score > s.chosen.score]
        assert all(c.spread is not None and not c.agrees for c in above)
        assert any(c.stabilised for c in s.candidates)  # 16 RBFs, ridge 1e-6 on 40 s
        assert s.chosen.fit[0] > 85.0 and s.chosen.fit[1] > 60.0
        text = "\n".join(s.table())
        assert "stabilised in a fold: not scored" in text and text.count("*") == 1

    def test_coarse_cells_keep_the_simplest_end_of_each_axis(self):
        assert coarse_cells(8, 6) == [(i, j) for i in (0, 2, 4, 6) for j in (1, 3, 5)]
        assert coarse_cells(3, 2) == [(i, j) for i in range(3) for j in range(2)]

    def test_the_climb_ends_on_a_cell_no_neighbour_beats(self, short, monkeypatch):
        """Past WHOLE_GRID_SECONDS of held-out data: the coarse cells and a climb, fewer
        candidates than the grid, and the choice is a local best (every grid neighbour
        looked at)."""
        monkeypatch.setattr(dictionary_search, "WHOLE_GRID_SECONDS", 10.0)
        s = search_dictionary([short], make_folds([short], 5), dt=DT)
        cells = {(N_RBF_GRID.index(c.n_rbf), RIDGE_GRID.index(c.ridge)): c
                 for c in s.candidates}
        assert set(coarse_cells(len(N_RBF_GRID), len(RIDGE_GRID))) <= set(cells)
        assert len(cells) < s.grid_size == len(N_RBF_GRID) * len(RIDGE_GRID)
        best = max((c for c in s.candidates if not c.skipped and not c.error),
                   key=lambda c: c.score)
        i, j = N_RBF_GRID.index(best.n_rbf), RIDGE_GRID.index(best.ridge)
        for cell in ((i - 1, j), (i + 1, j), (i, j - 1), (i, j + 1)):
            if 0 <= cell[0] < len(N_RBF_GRID) and 0 <= cell[1] < len(RIDGE_GRID):
                assert cell in cells and not cells[cell].score > best.score


class TestIdentifyValidation:
    def test_short_excitation_is_cross_validated_on_measurements(self, short):
        ident = identify([short], grids=((4, 6), (1e-4, 1e-2)))
        src = ident.model.source
        assert src["validation"]["scheme"] == "5-fold blocked"
        assert src["validation"]["observer_fed"] == "measured"
        chosen = src["dictionary_search"]["chosen"]
        assert (chosen["n_rbf"], chosen["ridge"]) == (ident.search.chosen.n_rbf,
                                                      ident.search.chosen.ridge)
        assert ident.model.dictionary.n_rbf == chosen["n_rbf"]
        fit = ident.model.fit
        # Fed the sensors' noise, the figures sit below those of the true h, w.
        true = evaluate(ident.model, [Record(short.t, short.u, short.y, "t", short.voltage)])
        noisy = evaluate(ident.model, [short])
        assert noisy["observer/drag_force"] < true["observer/drag_force"]
        assert 0.0 < fit["observer_rms/drag_force"] < 0.3
        assert fit["observer_p95/ground_force"] > fit["observer_rms/ground_force"] > 0.0
        # 40 s: the verdict asks for more, and says how much.
        assert src["data_verdict"]["enough"] is False
        text = format_report(ident)
        assert f"record about {ENOUGH_SECONDS - 40:.0f} s more" in text
        assert "observer fed the measured (from /evie/state)" in text

    def test_fixed_rbf_count_searches_the_ridge_only(self, short):
        ident = identify([short], dictionary_options={"n_rbf": 5}, grids=((4, 6), (1e-4, 1e-2)))
        assert {c.n_rbf for c in ident.search.candidates} == {5}
        assert ident.model.dictionary.n_rbf == 5
        both = identify([short], dictionary_options={"n_rbf": 5, "ridge": 1e-3})
        assert both.search is None and both.model.source["ridge"] == 1e-3

    def test_short_records_are_held_out_whole(self):
        recs = [excitation(6.0, seed=40 + i, every=3.0) for i in range(6)]
        ident = identify(recs, grids=((4,), (1e-3,)), allow_weak=True)  # 36 s in all
        src = ident.model.source
        assert src["validation"]["scheme"] == "5-fold leave-records-out"
        assert sorted(src["validation_records"]) == sorted(r.name for r in recs)
        assert src["samples"]["validation"] == sum(len(r) for r in recs)


class TestVerdict:
    def test_coverage_counts_pushes_contact_and_thin_bands(self):
        t = np.arange(1000) * DT
        h = np.where(t < 5.0, 3e-3, 1e-4)  # half the run in contact
        f = np.zeros(1000)
        f[100:110], f[300:305], f[500:] = -4.5, 2.0, -0.06  # two pushes, a buoyancy change
        y = np.column_stack([h, np.zeros(1000), np.zeros(1000), np.zeros(1000)])
        rec = Record(t, np.column_stack([np.full(1000, 0.35), f]), y, "r", np.full(1000, 12.0))
        cov = coverage([rec], np.array([1e-4, 1e-3, 3e-3, 5e-3]), parameters=100)
        assert (cov.pushes_toward, cov.pushes_away) == (1, 1)  # the offset is no push
        assert cov.strongest_toward == pytest.approx(4.5)
        assert cov.contact_share == pytest.approx(0.5) and cov.samples_per_parameter == 10.0
        assert [b[:2] for b in cov.thin_bands] == [(1e-3, 3e-3)]
        enough, lines = verdict(cov, {"observer_rms/drag_force": 0.1,
                                      "observer_p95/drag_force": 0.2})
        assert not enough
        assert "Fd validation error 0.100 N RMS, 0.200 N at the 95th percentile" in lines[1]
        assert "heights 1.00 to 3.00 mm seen in 0.0 % of samples" in lines
        last = lines[-1]
        assert last.startswith("verdict: record about 80 s more between 9 and 15 V")
        assert "sits on the surface too long" in last and "between 1.0 and 3.0 mm" in last


class TestWeak:
    GOOD = {"observer/ground_force": 95.0, "observer/drag_force": 80.0,
            "fold_spread/ground_force": 0.01, "fold_spread/drag_force": 0.05}

    def test_a_model_the_data_determine_passes(self):
        assert check_weak(self.GOOD, False, "4 RBFs") == []

    @pytest.mark.parametrize(("change", "words"), [
        ({"observer/drag_force": 41.0}, r"drag_force validates at 41\.0 % \(< 50 %\)"),
        ({"observer/ground_force": float("nan")}, r"ground_force validates at nan %"),
        ({"fold_spread/drag_force": 0.12}, r"the fold models disagree on drag_force by 0\.12 "),
    ])
    def test_a_weak_model_is_refused_in_one_line(self, change, words):
        fit = {**self.GOOD, **change}
        with pytest.raises(WeakModelError, match=r"^refused: the dictionary model \(9 RBFs\) "
                                                 r"is not determined by these data: " + words):
            check_weak(fit, False, "9 RBFs")
        (note,) = check_weak(fit, True, "9 RBFs")
        assert note.startswith("weak (written: --allow-weak): ") and "\n" not in note

    def test_the_fold_spread_grows_with_the_dictionary(self, short):
        """Fold models of 4 RBFs agree on 40 s of data; those of 16 RBFs with no ridge do
        not: the spread that check_weak limits."""
        folds = make_folds([short], 5)

        def spread(q: int, ridge: float) -> float:
            d = dictionary_for([short], q)
            fit = cross_validate(lambda recs: identify_dictionary(
                list(recs), dt=DT, dictionary=d, ridge=ridge), folds, spread=True)
            return fit["fold_spread/drag_force"]

        small, large = spread(4, 1e-4), spread(16, 1e-6)
        assert small < SPREAD_LIMIT < large


class TestBounds:
    def test_more_samples_than_identify_takes_are_refused_before_any_fit(self):
        n = MAX_SAMPLES + 1
        t = np.arange(n) * DT
        rec = Record(t, np.ones((n, 2)), np.ones((n, 4)), "long", np.ones(n))
        with pytest.raises(DataTooLongError, match=r"^360,001 samples at dt 0.01 s, more "
                                                   r"than the 360,000 identify takes"):
            identify([rec])

    def test_a_diverged_validation_is_refused(self):
        fit = {"observer/ground_force": 95.0, "horizon/height": float("nan"),
               "horizon/velocity": float("inf"), "fold_spread/drag_force": float("nan")}
        with pytest.raises(UnstableModelError, match=r"refused: the feedthrough form's "
                                                     r"validation is not finite "
                                                     r"\(horizon/height, horizon/velocity\)"):
            check_finite(fit, "feedthrough", allow_unstable=False)
        (note,) = check_finite(fit, "feedthrough", allow_unstable=True)
        assert note.startswith("diverged (written: --allow-unstable)")
        assert check_finite({"observer/height": 99.0}, "dictionary", False) == []
