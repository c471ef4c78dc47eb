"""The controller-spec grammar: every form parsed into its parts, named in tables, and refused in one voice."""

import pytest

from controllers.specs import ControllerSpec


@pytest.mark.parametrize(
    ("text", "kind", "name", "model", "filtered", "compiled", "label"),
    [
        ("mpc", "name", "mpc", None, False, False, "mpc"),
        ("mpc-of:output", "name", "mpc-of", "output", False, False, "mpc-of:output"),
        ("filtered:pid", "name", "pid", None, True, False, "filtered:pid"),
        ("c:filtered:lqr-of", "name", "lqr-of", None, True, True, "c:filtered:lqr-of"),
        ("sb3:agents/PAM-v0/sac/model.zip", "agent", "agents/PAM-v0/sac/model.zip", None, False, False, "sb3:sac"),
        ("sb3:runs/td3.zip", "agent", "runs/td3.zip", None, False, False, "sb3:td3"),
        (
            "sb3:agents/PAM-v0/fronts/sac-rate0.1-seeds",
            "agent",
            "agents/PAM-v0/fronts/sac-rate0.1-seeds",
            None,
            False,
            False,
            "sb3:sac-rate0.1-seeds",  # a folder's dots are its name's, not a suffix
        ),
        ("filtered:sb3:runs/sac/seed-3", "agent", "runs/sac/seed-3", None, True, False, "filtered:sb3:sac/seed-3"),
        (
            "c:filtered:sb3:runs/sac/seed-1/model.zip",
            "agent",
            "runs/sac/seed-1/model.zip",
            None,
            True,
            True,
            "c:filtered:sb3:sac/seed-1",
        ),
        ("my_pkg.policies:Mine", "user", "my_pkg.policies", "Mine", False, False, "my_pkg.policies:Mine"),
        ("filtered:path/to/p.py:Mine", "user", "path/to/p.py", "Mine", True, False, "filtered:p.py:Mine"),
        (
            "/home/me/long/folder/my_policy.py:MyPolicy",
            "user",
            "/home/me/long/folder/my_policy.py",
            "MyPolicy",
            False,
            False,
            "my_policy.py:MyPolicy",
        ),
    ],
)
def test_every_form_of_the_grammar_parses_into_its_parts(text, kind, name, model, filtered, compiled, label):
    spec = ControllerSpec.parse(text)
    assert (spec.kind, spec.name, spec.model, spec.filtered, spec.compiled) == (kind, name, model, filtered, compiled)
    assert spec.label == label
    assert spec.text == text


def test_offset_free_is_the_disturbance_model_or_the_presets():
    assert ControllerSpec.parse("mpc-of:input").offset_free == "input"
    assert ControllerSpec.parse("lqr-of").offset_free is True
    assert ControllerSpec.parse("mpc").offset_free is False
    assert ControllerSpec.parse("sb3:runs/x-of.zip").offset_free is False


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("bogus", r"unknown controller 'bogus'; valid are \['lqr'"),
        ("filtered:bogus", r"unknown controller 'bogus' \(in 'filtered:bogus'\)"),
        ("", r"unknown controller ''"),
        ("filtered:", r"filtered: wraps one controller spec"),
        ("filtered:filtered:pid", r"filtered: wraps one controller spec"),
        ("c:c:mpc", r"c: one of \['lqr', 'mpc', 'lqr-of', 'mpc-of'\]"),
        ("mpc:output", r"a disturbance model follows an offset-free name"),
        ("mpc-of:wind", r"unknown disturbance model .wind. in mpc-of:wind; valid models are \[.output., .input., .load.\]"),
        ("koopman-mpc-of:output", r"a disturbance model follows an offset-free name"),
    ],
)
def test_a_spec_outside_the_grammar_is_refused_naming_what_is_valid(text, message):
    with pytest.raises(ValueError, match=message):
        ControllerSpec.parse(text)


def test_check_refuses_what_the_env_cannot_run():
    with pytest.raises(ValueError, match=r"adaptive-mpc re-linearizes a nonlinear model; PAM-v0 has none"):
        ControllerSpec.parse("adaptive-mpc").check("PAM-v0")
    with pytest.raises(ValueError, match=r"c: compiles one of .* not 'pid'"):
        ControllerSpec.parse("c:pid").check("PAM-v0")
    with pytest.raises(ValueError, match=r"agent file nowhere/model.zip does not exist"):
        ControllerSpec.parse("filtered:sb3:nowhere/model.zip").check("PAM-v0")
    ControllerSpec.parse("c:filtered:pid").check("PAM-v0")  # the filter compiled, PID in Python: allowed on a linear env
    with pytest.raises(ValueError, match=r"c: compiles one of"):
        ControllerSpec.parse("c:filtered:pid").check("PAMNonlinear-v0")
