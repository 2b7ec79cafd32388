"""The suite's order under pytest-xdist (tests/conftest.py ``deal``): every known-long module heads a worker's share."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

from conftest import LONG_TESTS, _group, _shares, _weight, deal


@dataclass(frozen=True)
class _Item:
    nodeid: str


def _items() -> list[_Item]:
    out = []
    for m in range(20):  # 20 short modules of 7 tests
        out += [_Item(f"tests/test_short{m}.py::test_{k}") for k in range(7)]
    out += [_Item(f"tests/test_long_a.py::test_{k}") for k in range(3)]  # collected last, as they were
    out += [_Item(f"tests/test_long_b.py::test_{k}") for k in range(2)]
    out += [_Item("tests/test_long_c.py::test_0")]
    return out


WEIGHTS = {"tests/test_long_a.py": 100.0, "tests/test_long_b.py": 60.0, "tests/test_long_c.py": 50.0}


def _item_weight(item: _Item) -> float:
    return WEIGHTS.get(item.nodeid.split("::")[0], 0.0)


def _item_group(item: _Item) -> str:
    """test_long_a's tests read one module fixture (they stay together); every other test is alone."""
    return "a" if item.nodeid.startswith("tests/test_long_a.py") else item.nodeid


def test_shares_are_xdist_worksteals_first_split():
    assert _shares(146, 4) == [36, 36, 37, 37] and sum(_shares(7, 3)) == 7


def test_the_long_modules_head_the_shares_whole_and_by_weight():
    items = _items()
    out = deal(items, 4, _item_weight, _item_group)
    assert sorted(i.nodeid for i in out) == sorted(i.nodeid for i in items)  # nothing lost or doubled
    heads, start = [], 0
    for size in _shares(len(items), 4):
        share = out[start:start + size]
        start += size
        heads.append(share[0].nodeid.split("::")[0])
        long_at = [k for k, i in enumerate(share) if _item_weight(i) > 0]
        assert long_at == list(range(len(long_at))), f"expected the long tests first in a share, got {long_at}"
    # longest first, each to the least loaded share: a's three tests (300 s, one fixture) on one worker, b's two
    # (60 s each) and c's one on the next three
    assert heads == ["tests/test_long_a.py", "tests/test_long_b.py", "tests/test_long_b.py", "tests/test_long_c.py"]
    a = [k for k, i in enumerate(out) if i.nodeid.startswith("tests/test_long_a.py")]
    assert a == list(range(a[0], a[0] + 3)), "tests of one module fixture stay together (it is built once)"
    # the short modules keep their order
    short = [i.nodeid for i in out if "short" in i.nodeid]
    assert short == [i.nodeid for i in items if "short" in i.nodeid]


def test_the_longest_matching_prefix_weighs():
    name = "tests/test_beyond.py::test_limit_aware_law_converges_within_the_caps_in_lockstep"
    assert _weight(name + "[beyond-nominal-ardupilot]") == LONG_TESTS[name + "[beyond-nominal-ardupilot]"]
    assert _weight(name + "[beyond-nominal-px4-j50]") == LONG_TESTS[name]
    assert _weight("tests/test_frames.py::test_x") == 0.0


def test_every_listed_long_test_exists():
    root = Path(__file__).resolve().parent.parent
    for prefix in LONG_TESTS:
        path, _, name = prefix.partition("::")
        assert (root / path).is_file(), f"LONG_TESTS names {path}, which is not there"
        fn = name.split("[")[0]
        assert not fn or re.search(rf"^def {re.escape(fn)}\w*\(", (root / path).read_text(), re.M), (
            f"LONG_TESTS names {prefix}: no such test function in {path}")


@dataclass(frozen=True)
class _Def:
    scope: str


@dataclass(frozen=True)
class _Info:
    name2fixturedefs: dict


@dataclass(frozen=True)
class _Spec:
    params: dict = field(default_factory=dict)


@dataclass(frozen=True)
class _Fixtured:
    """What _group reads of a pytest item: its node id, fixture definitions (by name) and parameters."""

    nodeid: str
    _fixtureinfo: _Info
    callspec: _Spec


def _fixtured(nodeid: str, scopes: dict[str, str], params: dict | None = None) -> _Fixtured:
    return _Fixtured(nodeid, _Info({name: [_Def(scope)] for name, scope in scopes.items()}), _Spec(params or {}))


def test_a_parametrized_session_fixture_groups_its_readers_across_modules():
    """The ground-start pair (one session fixture instance per dialect) is read by the repeatability and the hash
    test: the tests of one dialect are one group, whatever their module; the unparametrized session fixtures
    (tmp_path_factory, scenario_dir) group nothing; module fixtures group within their module only."""
    session = {"ground_start_runs": "session", "tmp_path_factory": "session", "scenario_dir": "session"}
    hashed = _fixtured("tests/test_trajectory_hashes.py::test_h[px4]", session, {"ground_start_runs": "px4"})
    repeat = _fixtured("tests/test_ground_start_repeatable.py::test_r[px4]", session, {"ground_start_runs": "px4"})
    other = _fixtured("tests/test_ground_start_repeatable.py::test_r[ardupilot]", session,
                      {"ground_start_runs": "ardupilot"})
    assert _group(hashed) == _group(repeat) != _group(other)
    alone = _fixtured("tests/test_x.py::test_a", {"tmp_path_factory": "session", "scenario_dir": "session"})
    assert _group(alone) == "tests/test_x.py::test_a"
    mod_a = _fixtured("tests/test_x.py::test_a", {"run": "module"}, {"run": "p"})
    mod_b = _fixtured("tests/test_y.py::test_b", {"run": "module"}, {"run": "p"})
    assert _group(mod_a) != _group(mod_b)
    assert _group(mod_a) == _group(_fixtured("tests/test_x.py::test_c", {"run": "module"}, {"run": "p"}))
