"""Property: any edit of a valid case either loads (and a solver can start) or is refused with
one clean line; never a traceback."""

from __future__ import annotations

import copy
import importlib
import tomllib

import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from verification.case import CASES_DIR, load_case
from verification.schema import CaseError

BASE = {name: tomllib.loads((CASES_DIR / f"{name}.toml").read_text())
        for name in ("disk_compression", "die_forging")}

scalars = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**6, 10**6), st.booleans(),
    st.text(max_size=8), st.sampled_from(["swift", "linear", "none", "rigid", "elastic",
                                          "above", "below", "disk", "rectangle", "polygon",
                                          "aluminium", "steel", "upper", "lower"]))
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=4), max_leaves=8)


def leaf_paths(node, prefix=()):
    if isinstance(node, dict):
        for key, value in node.items():
            yield prefix + (key,)
            yield from leaf_paths(value, prefix + (key,))
    elif isinstance(node, list):
        for i, value in enumerate(node):
            if isinstance(value, (dict, list)):
                yield from leaf_paths(value, prefix + (i,))


@st.composite
def edited_cases(draw):
    name = draw(st.sampled_from(sorted(BASE)))
    raw = copy.deepcopy(BASE[name])
    for _ in range(draw(st.integers(1, 3))):
        paths = list(leaf_paths(raw))
        path = draw(st.sampled_from(paths))
        node = raw
        for key in path[:-1]:
            node = node[key]
        action = draw(st.sampled_from(["replace", "delete", "add"]))
        if action == "replace":
            node[path[-1]] = draw(values)
        elif action == "delete":
            del node[path[-1]]
        elif isinstance(node, dict):
            node[draw(st.text("abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=12))] = (
                draw(values))
    return raw


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(raw=edited_cases())
def test_random_edits_load_or_fail_cleanly(raw, tmp_path_factory):
    try:
        text = tomli_w.dumps(raw)
    except (TypeError, ValueError):
        return  # not expressible as TOML (e.g. mixed-type arrays in old TOML): no file to test
    path = tmp_path_factory.mktemp("fuzz") / "edited.toml"
    path.write_text(text)
    try:
        case = load_case(str(path))
    except CaseError as exc:
        message = str(exc)
        assert message.startswith("edited.toml"), message
        assert "\n" not in message
        return
    problem = case.problem()
    assert problem["loading"]["h0"] > 0
    tomllib.loads(case.resolved_toml())
    for package in ("sph", "fem_reference"):
        module = importlib.import_module(package)
        if hasattr(module, "check"):
            try:
                module.check(problem)
            except module.InputError as exc:
                assert "\n" not in str(exc)
