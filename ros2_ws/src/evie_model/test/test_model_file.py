"""Model file: exact round trip, atomic writes, and one named failure per malformed field."""

from __future__ import annotations

import copy
import datetime
import os
from pathlib import Path

import numpy as np
import pytest
import yaml

from evie_model.errors import ModelFileError
from evie_model.lifted import OUTPUTS, lift
from evie_model.model_file import FORMAT, load_model, model_to_dict, save_model

ARRAYS = ("A", "B", "C", "D", "Al", "Bl", "u0", "y0")


def make_model(seed: int = 1, noise: bool = True, feedthrough: bool = True):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((4, 4))
    A *= 0.95 / np.max(np.abs(np.linalg.eigvals(A)))
    B, C, D = rng.standard_normal((4, 2)), rng.standard_normal((4, 4)), rng.standard_normal((4, 2))
    kw = {}
    if noise:
        G = rng.standard_normal((8, 8))
        W = G @ G.T * 1e-4
        kw = {"Q": W[:4, :4], "R": W[4:, 4:], "S": W[:4, 4:]}
    return lift(
        A, B, C, D, dt=0.01, feedthrough=feedthrough,
        u0=np.array([0.35, 0.0]), y0=np.array([1.5e-3, 0.0, 0.21, -0.01]),
        fit={"sim/height": 97.5, "observer/ground_force": 91.25},
        source={"bags": ["run1.mcap", Path("run2.mcap")], "samples": np.int64(50_000),
                "dt": np.float64(0.01), "date": datetime.date(2026, 1, 2),
                "command": "ros2 run evie_estimator identify run1.mcap -o model.yaml"},
        **kw,
    )


def assert_same(a, b):
    for key in ARRAYS + ("Q", "R", "S"):
        x, y = getattr(a, key), getattr(b, key)
        if x is None:
            assert y is None
        else:
            np.testing.assert_array_equal(x, y)  # bit for bit
    assert (a.dt, a.inputs, a.outputs, a.feedthrough) == (b.dt, b.inputs, b.outputs,
                                                          b.feedthrough)
    assert a.fit == b.fit


class TestRoundTrip:
    @pytest.mark.parametrize("noise", [True, False])
    @pytest.mark.parametrize("feedthrough", [True, False])
    def test_exact(self, tmp_path, noise, feedthrough):
        model = make_model(noise=noise, feedthrough=feedthrough)
        path = save_model(model, tmp_path / "model.yaml")
        loaded = load_model(path)
        assert_same(model, loaded)
        assert loaded.source == {
            "bags": ["run1.mcap", "run2.mcap"], "samples": 50_000, "dt": 0.01,
            "date": "2026-01-02",
            "command": "ros2 run evie_estimator identify run1.mcap -o model.yaml",
        }

    def test_readable_yaml(self, tmp_path):
        path = save_model(make_model(), tmp_path / "model.yaml")
        text = path.read_text()
        assert text.startswith("# EVIE lifted ground-effect model")
        assert "feedthrough: true   X[k+1] = Al X[k] + (Bl - Al D) du[k] + D du[k+1]" in text
        assert "outputs: [height, velocity, ground_force, drag_force]" in text
        doc = yaml.safe_load(text)
        assert list(doc)[:6] == ["format", "version", "kind", "dt", "inputs", "outputs"]
        assert doc["format"] == FORMAT and len(doc["A"]) == 4 and len(doc["A"][0]) == 4

    def test_loaded_model_steps_like_the_original(self, tmp_path):
        model = make_model()
        loaded = load_model(save_model(model, tmp_path / "m.yaml"))
        X, u = np.array([2e-3, 0.01, 0.3, -0.02]), np.array([0.3, 1.0])
        np.testing.assert_array_equal(model.step(X, u, u), loaded.step(X, u, u))


class TestAtomicWrite:
    def test_failed_write_keeps_old_file(self, tmp_path, monkeypatch):
        path = save_model(make_model(seed=1), tmp_path / "model.yaml")
        before = path.read_bytes()

        def broken_replace(src, dst):
            raise OSError(28, "No space left on device")

        monkeypatch.setattr(os, "replace", broken_replace)
        with pytest.raises(ModelFileError, match="cannot write: .*No space left"):
            save_model(make_model(seed=2), path)
        assert path.read_bytes() == before
        assert sorted(p.name for p in tmp_path.iterdir()) == ["model.yaml"]  # no temp left

    def test_unstorable_source_fails_before_touching_the_file(self, tmp_path):
        path = save_model(make_model(), tmp_path / "model.yaml")
        before = path.read_bytes()
        bad = make_model()
        object.__setattr__(bad, "source", {"bag": object()})
        with pytest.raises(ModelFileError, match=r"source\.bag: object cannot be stored"):
            save_model(bad, path)
        assert path.read_bytes() == before
        assert len(list(tmp_path.iterdir())) == 1

    def test_missing_folder(self, tmp_path):
        with pytest.raises(ModelFileError, match="does not exist"):
            save_model(make_model(), tmp_path / "nope" / "model.yaml")

    def test_not_a_model(self, tmp_path):
        with pytest.raises(ModelFileError, match="expected a LiftedModel"):
            save_model({"A": 1}, tmp_path / "model.yaml")


def _mutations():
    """(id, edit of the file's dict, key the error must name, text the reason must hold)."""

    def set_(key, value):
        def edit(doc):
            doc[key] = value
        return edit

    def drop(key):
        def edit(doc):
            del doc[key]
        return edit

    def nested(outer, key, value):
        def edit(doc):
            doc[outer][key] = value
        return edit

    def elem(key, r, c, value):
        def edit(doc):
            doc[key][r][c] = value
        return edit

    def asym_q(doc):
        doc["noise"]["Q"][0][1] += 1.0

    def neg_r(doc):
        doc["noise"]["R"] = (-np.eye(4)).tolist()

    def drop_s(doc):
        del doc["noise"]["S"]

    return [
        ("missing-A", drop("A"), "A", "missing"),
        ("unknown-key", set_("Aa", 1), "Aa", "unknown key"),
        ("format", set_("format", "pickle"), "format", "must be 'evie_lifted_model'"),
        ("version-newer", set_("version", 3), "version", "newer"),
        ("version-text", set_("version", "1"), "version", "integer"),
        ("dt-zero", set_("dt", 0.0), "dt", "> 0"),
        ("dt-negative", set_("dt", -0.01), "dt", "> 0"),
        ("dt-text", set_("dt", "10ms"), "dt", "number of seconds"),
        ("dt-nan", set_("dt", float("nan")), "dt", "> 0"),
        ("A-shape", set_("A", np.eye(3).tolist()), "A", "shape (4, 4)"),
        ("A-ragged", set_("A", [[1.0, 2.0], [3.0]]), "A", "numeric of shape"),
        ("B-nan", elem("B", 1, 0, float("nan")), "B", "NaN or infinite"),
        ("C-inf", elem("C", 0, 0, float("inf")), "C", "NaN or infinite"),
        ("C-text", elem("C", 2, 1, "1e-3"), "C", "write 1.0e-3"),
        ("D-bool", elem("D", 0, 0, True), "D", "not a number"),
        ("Al-inconsistent", elem("Al", 0, 0, 12.0), "Al", "is not C A C^-1"),
        ("Bl-inconsistent", elem("Bl", 3, 1, 12.0), "Bl", "is not C B"),
        ("u0-length", nested("operating_point", "u0", [0.35]), "operating_point.u0",
         "shape (2,)"),
        ("op-missing-y0", set_("operating_point", {"u0": [0.0, 0.0]}), "operating_point",
         "u0 and y0"),
        ("Q-asymmetric", asym_q, "noise.Q", "symmetric"),
        ("R-not-psd", neg_r, "noise.R", "positive semi-definite"),
        ("noise-missing-S", drop_s, "noise", "Q, R and S"),
        ("outputs-text", set_("outputs", "height"), "outputs", "list of names"),
        ("outputs-duplicate", set_("outputs", ["height", "height", "a", "b"]), "outputs",
         "unique"),
        ("inputs-count", set_("inputs", ["thrust"]), "B", "shape (4, 1)"),
        ("feedthrough-text", set_("feedthrough", "yes"), "feedthrough", "true or false"),
        ("fit-text", set_("fit", {"sim/height": "good"}), "fit", "number"),
        ("fit-list", set_("fit", [1, 2]), "fit", "mapping"),
        ("source-list", set_("source", ["a"]), "source", "mapping"),
    ]


class TestMalformed:
    @pytest.fixture
    def doc(self):
        return model_to_dict(make_model())

    @pytest.mark.parametrize(("edit", "key", "reason"),
                             [m[1:] for m in _mutations()], ids=[m[0] for m in _mutations()])
    def test_each_bad_field_is_named(self, tmp_path, doc, edit, key, reason):
        doc = copy.deepcopy(doc)
        edit(doc)
        path = tmp_path / "bad.yaml"
        path.write_text(yaml.safe_dump(doc, sort_keys=False))
        with pytest.raises(ModelFileError) as info:
            load_model(path)
        assert info.value.key == key
        assert reason in info.value.reason
        assert str(path) in str(info.value) and key in str(info.value)

    def test_not_yaml(self, tmp_path):
        path = tmp_path / "bad.yaml"
        path.write_text("A: [1, 2\nB: }\n")
        with pytest.raises(ModelFileError, match="not valid YAML") as info:
            load_model(path)
        assert info.value.key == "<yaml>"

    def test_python_tags_are_refused(self, tmp_path):
        path = tmp_path / "evil.yaml"
        path.write_text("A: !!python/object/apply:os.system ['echo hi']\n")
        with pytest.raises(ModelFileError, match="not valid YAML"):
            load_model(path)

    def test_top_level_not_a_mapping(self, tmp_path):
        path = tmp_path / "list.yaml"
        path.write_text("- 1\n- 2\n")
        with pytest.raises(ModelFileError, match="mapping") as info:
            load_model(path)
        assert info.value.key == "<top>"

    def test_missing_file(self, tmp_path):
        with pytest.raises(ModelFileError, match="cannot read") as info:
            load_model(tmp_path / "absent.yaml")
        assert info.value.key == "<file>"


class TestModelMetadata:
    """k_T and the default path, shared by the observer and the controller."""

    @pytest.mark.parametrize(("source", "expected"), [
        ({"k_thrust": 2.5e-3}, (2.5e-3, "model file")),
        ({"plant": {"k_T": 3e-3}}, (3e-3, "model file")),
        ({"thrust_coefficient": True}, (1e-3, "parameter")),  # a bool is no k_T
        ({"k_thrust": -1.0}, (1e-3, "parameter")),
        ({}, (1e-3, "parameter")),
    ])
    def test_thrust_coefficient_from_source_or_fallback(self, source, expected):
        from evie_model.model_file import thrust_coefficient

        assert thrust_coefficient(source, 1e-3) == expected

    def test_default_model_path_is_the_installed_one(self, tmp_path):
        from evie_model.model_file import resolve_model_path

        default = resolve_model_path("default")
        assert default == resolve_model_path("")
        assert default.parts[-3:] == ("evie_model", "models", "default.yaml")
        assert default.is_file()
        assert resolve_model_path(str(tmp_path / "m.yaml")) == tmp_path / "m.yaml"


class TestHostileFiles:
    """What a node that loads a model must survive: refused in one line, quickly, before
    anything large is built (each of these hung or ran for tens of seconds before)."""

    def test_alias_bomb_is_refused_before_it_expands(self, tmp_path):
        path = tmp_path / "bomb.yaml"
        save_model(make_model(), path)
        lines = ['a0: &a0 [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]']
        lines += [f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 10) + "]" for i in range(1, 9)]
        path.write_text(path.read_text() + "\n".join(["bomb:"] + ["  " + ln for ln in lines]))
        with pytest.raises(ModelFileError, match="aliases"):
            load_model(path)

    def test_a_file_larger_than_a_model_is_refused_unread(self, tmp_path):
        from evie_model.model_file import MAX_MODEL_BYTES

        path = tmp_path / "big.yaml"
        save_model(make_model(), path)
        with open(path, "a") as fh:
            fh.write("# " + "x" * MAX_MODEL_BYTES + "\n")
        with pytest.raises(ModelFileError, match="more than the"):
            load_model(path)

    @pytest.mark.parametrize("device", ["/dev/zero", "/dev/urandom"])
    def test_devices_are_refused(self, device):
        with pytest.raises(ModelFileError, match="not a regular file"):
            load_model(device)

    def test_a_fifo_is_refused_without_blocking(self, tmp_path):
        path = tmp_path / "fifo.yaml"
        os.mkfifo(path)
        with pytest.raises(ModelFileError, match="not a regular file"):
            load_model(path)

    @pytest.mark.parametrize("dt", [1e-6, 1000.0])
    def test_a_dt_no_node_can_run_is_refused_by_the_node_setup(self, tmp_path, dt):
        from evie_model.model_file import check_node_dt

        path = tmp_path / "dt.yaml"
        save_model(make_model(), path)
        path.write_text(path.read_text().replace("dt: 0.01", f"dt: {dt:.1e}"))
        model = load_model(path)  # the format takes any dt > 0 ...
        with pytest.raises(ModelFileError, match="a node runs models of 0.0005 to 0.5 s"):
            check_node_dt(model)  # ... the observer and the controller do not

    def test_saved_model_is_readable_by_others(self, tmp_path):
        path = tmp_path / "m.yaml"
        save_model(make_model(), path)
        assert path.stat().st_mode & 0o044 == 0o044


def make_dictionary_model(seed: int = 3, lifted: bool = True):
    """A synthetic dictionary-lifted model (values random, shapes and structure real)."""
    from evie_model.dictionary import RbfDictionary
    from evie_model.dictionary_model import DictionaryModel

    d = RbfDictionary(centres=[0.0, 1e-3, 3e-3], widths=[5e-4, 1e-3, 2e-3],
                      products=("one", "thrust", "velocity"),
                      extras=("velocity_abs_velocity",), thrust_scale=0.35,
                      velocity_scale=0.01, height_range=(-2e-4, 5e-3),
                      input_products=("external_force",), force_scale=5.0)
    rng = np.random.default_rng(seed)
    n, m = 4 + d.size, 2
    A = rng.standard_normal((n, n))
    A *= 0.9 / np.max(np.abs(np.linalg.eigvals(A)))
    G = rng.standard_normal((n, n)) * 1e-3
    J = rng.standard_normal((n - 2, n - 2)) * 1e-2
    return DictionaryModel(
        dt=0.01, inputs=("thrust", "external_force"), outputs=OUTPUTS, dictionary=d, Al=A,
        Bl=rng.standard_normal((n, m)), D=rng.standard_normal((n, m)), u0=np.array([0.35, 0.0]),
        x0=rng.standard_normal(n), E=rng.standard_normal((n, d.input_size)),
        v0=rng.standard_normal(d.input_size), Q=G @ G.T, R_height=J @ J.T,
        R_velocity=J.T @ J, method="edmdc", fit={"observer/drag_force": 80.5},
        source={"command": "identify run.mcap -o m.yaml", "k_thrust": 2.43e-3},
        lifted=make_model() if lifted else None)


class TestDictionaryFile:
    DICT_ARRAYS = ("Al", "Bl", "D", "E", "u0", "x0", "v0", "Q", "R_height", "R_velocity")

    @pytest.mark.parametrize("lifted", [True, False])
    def test_round_trip_is_exact(self, tmp_path, lifted):
        from evie_model.dictionary_model import DictionaryModel

        model = make_dictionary_model(lifted=lifted)
        loaded = load_model(save_model(model, tmp_path / "dict.yaml"))
        assert isinstance(loaded, DictionaryModel)
        for key in self.DICT_ARRAYS:
            np.testing.assert_array_equal(getattr(loaded, key), getattr(model, key))
        for key in ("centres", "widths"):
            np.testing.assert_array_equal(getattr(loaded.dictionary, key),
                                          getattr(model.dictionary, key))
        assert loaded.state_names == model.state_names and loaded.method == "edmdc"
        assert loaded.fit == model.fit and loaded.source == model.source
        if lifted:  # the lifted model rides along without fit and source (the parent's)
            assert_same(loaded.lifted, model.lifted.__class__(
                **{**model.lifted.__dict__, "fit": {}, "source": {}}))
        else:
            assert loaded.lifted is None
        text = (tmp_path / "dict.yaml").read_text()
        assert text.startswith("# EVIE dictionary-lifted ground-effect model")
        assert "kind: dictionary" in text and "kind: gaussian_rbf_products" in text

    @pytest.mark.parametrize(("edit", "key", "reason"), [
        # one RBF fewer in the description than the matrices were identified with
        (lambda d: [d["dictionary"][k].pop() for k in ("centres", "widths")]
         + [d["dictionary"].pop(k) for k in ("names", "input_names", "check")],
         "dictionary", "describes 7 observables"),
        (lambda d: d["dictionary"]["widths"].__setitem__(2, 2.1e-3), "dictionary.check",
         "do not rebuild"),
        (lambda d: d["dictionary"].__setitem__("extras", []), "dictionary.names",
         "the description builds 9"),
        (lambda d: d["states"].reverse(), "states", "do not match the dictionary"),
        (lambda d: d["E"].pop(), "E", "shape"),
        (lambda d: d["operating_point"].pop("v0"), "operating_point", "v0"),
        (lambda d: d.pop("kind"), "kind", "missing"),
        (lambda d: d["lifted"].pop("Al"), "lifted.Al", "missing"),
    ])
    def test_mismatch_is_one_named_line(self, tmp_path, edit, key, reason):
        doc = model_to_dict(make_dictionary_model())
        edit(doc)
        path = tmp_path / "bad.yaml"
        path.write_text(yaml.safe_dump(doc, sort_keys=False))
        with pytest.raises(ModelFileError) as info:
            load_model(path)
        assert info.value.key == key
        assert reason in info.value.reason
        message = str(info.value)
        assert "\n" not in message and str(path) in message and key in message

    def test_version_1_lifted_file_still_loads(self, tmp_path):
        model = make_model()
        doc = model_to_dict(model)
        doc["version"] = 1
        del doc["kind"]
        path = tmp_path / "v1.yaml"
        path.write_text(yaml.safe_dump(doc, sort_keys=False))
        assert_same(load_model(path), model)
        doc["kind"] = "lifted"  # no kind in version 1
        path.write_text(yaml.safe_dump(doc, sort_keys=False))
        with pytest.raises(ModelFileError, match="unknown key") as info:
            load_model(path)
        assert info.value.key == "kind"
