"""Bad input gives clear errors that name the parameter, the value and what was expected."""

import dataclasses

import pytest

import ehra
from ehra.config import parse_override
from ehra.scenario import parse_scenario
from ehra.errors import ConfigError, EhraError, ParameterError, ReferenceSpecError
from ehra.params import Actuator, Control, Fluid, Rig
from ehra.references import Sine, load_csv
from ehra.sim import simulate


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: Actuator(volume_1=0.0), r"Actuator.volume_1 = 0.0 is out of range: expected \(0.0, inf\) m\^3"),
        (lambda: Actuator(volume_2=-1e-4), r"Actuator.volume_2 = -0.0001 is out of range"),
        (lambda: Actuator(inertia=-0.1), r"Actuator.inertia = -0.1 is out of range: expected \(0.0, inf\) kg m\^2"),
        (lambda: Fluid(bulk_modulus_design=0.0), r"Fluid.bulk_modulus_design = 0.0 is out of range"),
        (lambda: Fluid(bulk_modulus_liquid=-1.0), r"Fluid.bulk_modulus_liquid = -1.0"),
        (lambda: Control(sample_time=0.0), r"Control.sample_time = 0.0 is out of range: expected \(0.0, inf\) s"),
        (lambda: Control(sample_time=-1e-3), r"Control.sample_time = -0.001"),
        (lambda: Actuator(volume_1=1e-5), r"chamber 1 would vanish"),
        (lambda: Control(method="rk45"), r"Control.method = 'rk45' is not allowed"),
        (lambda: Actuator(inertia=float("nan")), r"Actuator.inertia = nan is out of range"),
    ],
)
def test_parameter_errors(make, match):
    with pytest.raises(ParameterError, match=match):
        make()


def test_errors_are_value_errors():
    assert issubclass(EhraError, ValueError)
    with pytest.raises(ValueError):
        Actuator(inertia=0.0)


def test_sample_time_must_divide_duration():
    with pytest.raises(ConfigError, match=r"sample time 0.001 s does not divide duration 1.0005 s"):
        simulate(None, "pid", "sinusoidal", duration=1.0005)


def test_unknown_names():
    with pytest.raises(ConfigError, match=r"unknown controller 'pidd': expected one of"):
        simulate(None, "pidd", "sinusoidal", duration=0.1)
    with pytest.raises(ReferenceSpecError, match=r"unknown case 'sine': expected one of"):
        simulate(None, "pid", "sine", duration=0.1)
    with pytest.raises(ConfigError, match=r"unknown plant 'amesim'"):
        simulate(None, "pid", "sinusoidal", plant="amesim", duration=0.1)
    with pytest.raises(ConfigError, match=r"unknown preset 'rig-v0'"):
        ehra.get_preset("rig-v0")


def test_unknown_config_keys():
    with pytest.raises(ConfigError, match=r"unknown config key 'durration'"):
        parse_scenario({"durration": 5.0})
    with pytest.raises(ConfigError, match=r"unknown key 'rig.actuator.inertai'"):
        parse_scenario({"rig": {"actuator": {"inertai": 0.2}}})
    with pytest.raises(ConfigError, match=r"unknown key 'gains.pid.kpp'"):
        parse_scenario({"gains": {"kpp": 1.0}})
    with pytest.raises(ConfigError, match=r"rig.actuator.inertia = 'heavy': expected a number"):
        parse_scenario({"rig": {"actuator": {"inertia": "heavy"}}})
    with pytest.raises(ConfigError, match=r"unknown case 'zigzag'"):
        parse_scenario({"case": "zigzag"})


def test_unknown_gain_keyword_in_api():
    with pytest.raises(ConfigError, match=r"unknown key 'gains.pid.k_p'"):
        simulate(None, "pid", "sinusoidal", duration=0.1, gains={"k_p": 3.0})


def test_override_parsing():
    assert parse_override("rig.actuator.inertia=0.2") == (["rig", "actuator", "inertia"], 0.2)
    assert parse_override("controller=ibsoc") == (["controller"], "ibsoc")
    with pytest.raises(ConfigError, match="expected key=value"):
        parse_override("duration")


def test_csv_reference_non_monotonic_time(tmp_path):
    p = tmp_path / "ref.csv"
    p.write_text("time,angle\n0,0\n0.1,0.01\n0.2,0.02\n0.15,0.03\n0.3,0.04\n0.4,0.05\n")
    with pytest.raises(ReferenceSpecError, match=r"ref.csv:5: time must be strictly increasing, got t = 0.15 s after 0.2 s"):
        load_csv(p)


def test_csv_reference_other_errors(tmp_path):
    with pytest.raises(ReferenceSpecError, match="does not exist"):
        load_csv(tmp_path / "missing.csv")
    p = tmp_path / "bad.csv"
    p.write_text("0,0\n0.1,abc\n")
    with pytest.raises(ReferenceSpecError, match=r"bad.csv:2: non-numeric value"):
        load_csv(p)


def test_infeasible_reference_rejected_or_warned():
    fast = Sine(amplitude=1.0, frequency=3.0)  # 18.8 rad/s > 10.05 rad/s pump limit
    with pytest.raises(ReferenceSpecError, match=r"exceeds the pump limit D_p\*w_max/D_a = 10.05 rad/s"):
        simulate(None, "pid", fast, duration=0.1)
    with pytest.warns(UserWarning, match="exceeds the pump limit"):
        simulate(None, "pid", fast, duration=0.1, allow_infeasible=True)


def test_batch_structure_mismatch():
    from ehra.disturbances import Disturbance
    from ehra.sim import simulate_batch

    # references of different kinds are one batch (ehra.references.Switched); a different
    # number of load steps is not
    dists = [Disturbance(step_times=(0.05,), step_values=(5.0,)), Disturbance(step_times=(0.02, 0.05), step_values=(5.0, -5.0))]
    with pytest.raises(ConfigError, match="differ in structure"):
        simulate_batch(None, "pid", Sine(), dists, duration=0.1)


def test_store_every_must_divide():
    with pytest.raises(ConfigError, match="store_every = 3 does not divide the 100 control steps"):
        simulate(None, "pid", "sinusoidal", duration=0.1, store_every=3)


# --------------------------------------------------------------- the top-level handler


@pytest.fixture
def boom_command(monkeypatch):
    """A subcommand ``boom`` whose entry raises what the test puts in ``raised`` (added
    the way any subcommand is: an entry of ``ehra.cli.COMMANDS``)."""
    import sys
    import types

    from ehra import cli

    raised = []
    mod = types.ModuleType("ehra_test_boom")
    mod.configure = lambda p: p.add_argument("--x", default="1")

    def main(args):
        import warnings

        warnings.warn("the boom is loud")
        raise raised[0]

    mod.main = main
    monkeypatch.setitem(sys.modules, "ehra_test_boom", mod)
    monkeypatch.setitem(cli.COMMANDS, "boom", ("ehra_test_boom", "raise"))
    return raised


def test_an_unexpected_exception_is_one_paragraph_and_exit_70(boom_command, monkeypatch, capsys):
    from ehra.cli import EXIT_INTERNAL, main

    monkeypatch.delenv("EHRA_DEBUG", raising=False)
    boom_command.append(ZeroDivisionError("float division by zero"))
    with pytest.warns(UserWarning, match="the boom is loud"):
        rc = main(["boom", "--x", "a b"])
    err = capsys.readouterr().err
    assert rc == EXIT_INTERNAL == 70
    assert "Traceback" not in err and err.count("\n") == 1, err  # one paragraph
    assert err.startswith("ehra boom: internal error: ZeroDivisionError: float division by zero.")
    assert "report it" in err and "`ehra boom --x 'a b'`" in err and "EHRA_DEBUG=1" in err


def test_with_ehra_debug_the_exception_propagates(boom_command, monkeypatch):
    from ehra.cli import main

    monkeypatch.setenv("EHRA_DEBUG", "1")
    boom_command.append(ZeroDivisionError("float division by zero"))
    with pytest.warns(UserWarning), pytest.raises(ZeroDivisionError):
        main(["boom"])


def test_user_errors_and_interrupts_keep_their_exit_codes(boom_command, monkeypatch, capsys):
    from ehra.cli import main

    monkeypatch.delenv("EHRA_DEBUG", raising=False)
    for exc, code, text in [(ConfigError("x = 1: expected 2"), 2, "ehra boom: error: x = 1: expected 2"),
                            (KeyboardInterrupt(), 130, "ehra boom: interrupted")]:
        boom_command[:] = [exc]
        with pytest.warns(UserWarning):
            assert main(["boom"]) == code
        assert capsys.readouterr().err.strip() == text


def test_warnings_print_as_one_ehra_line_without_source(boom_command, monkeypatch, capsys):
    """From the command line (``main()`` reading ``sys.argv``) a warning is
    ``ehra: warning: MESSAGE``, not Python's ``FILE:LINE: UserWarning`` plus a source line."""
    import sys
    import warnings

    from ehra.cli import main

    monkeypatch.delenv("EHRA_DEBUG", raising=False)
    monkeypatch.setattr(warnings, "showwarning", warnings.showwarning)  # restored after the test
    monkeypatch.setattr(sys, "argv", ["ehra", "boom"])
    boom_command.append(ConfigError("bad"))
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        assert main() == 2
    err = capsys.readouterr().err
    assert err.splitlines()[0] == "ehra: warning: the boom is loud", err
    assert ".py:" not in err and "UserWarning" not in err
