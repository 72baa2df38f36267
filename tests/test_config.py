"""Configuration: contract defaults, and one-line errors naming key and file (docs/contract.md: Configuration)."""

import pytest

from piezowatch.monitor.config import ConfigError, load_config


def write(tmp_path, text, name="piezowatch.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def error_of(path, **kw) -> str:
    with pytest.raises(ConfigError) as info:
        load_config(path, **kw)
    text = str(info.value)
    assert "\n" not in text
    return text


def test_defaults_are_the_contracts():
    cfg = load_config(None)
    assert cfg.zenoh.mode == "router"
    assert cfg.zenoh.listen == ["tcp/127.0.0.1:7447"]
    assert cfg.zenoh.connect == []
    assert cfg.zenoh.prefix == "piezo"
    assert cfg.state.dir == "./piezowatch-state"
    assert cfg.http.listen == "127.0.0.1:8321"
    assert cfg.http.token is None
    assert cfg.compensation.enabled is False and cfg.compensation.mode == "ipp"
    assert cfg.webhook == [] and cfg.alertmanager == [] and cfg.actuators == {}


SECRET = "whsec_cGllem93YXRjaC10ZXN0LXNlY3JldC0zMi1ieXRlcyEh"


def test_full_contract_example_loads(tmp_path):
    (tmp_path / "secret").write_text(SECRET + "\n")
    p = write(tmp_path, f"""
[zenoh]
mode = "peer"
listen = ["tcp/127.0.0.1:7500", "tcp/[::1]:7501"]
connect = ["tcp/10.0.0.2:7447"]
prefix = "plant/piezo"

[state]
dir = "/var/lib/piezowatch"

[http]
listen = ""
token = "t0ken"

[[webhook]]
url = "http://127.0.0.1:9000/hook"
secret = "{SECRET}"

[[webhook]]
url = "https://ops.example/hook"
secret_file = "{tmp_path / 'secret'}"
name = "ops"
group_by = ["site"]
max_attempts = 5

[[alertmanager]]
url = "http://127.0.0.1:9093"

[compensation]
enabled = true
mode = "model"

[actuators."plant-1/stack.3"]
kind = "stack"
capacitance_f = 2.2e-6
max_temp_c = 80
curie_c = 320

[models.state]
cold_rise_c = 1

[rules.overheating]
for_s = 2.0
""")
    cfg = load_config(p)
    assert cfg.source == str(p)
    assert cfg.zenoh.listen[1] == "tcp/[::1]:7501" and cfg.zenoh.prefix == "plant/piezo"
    assert cfg.http.listen == "" and cfg.http.token == "t0ken"
    assert [w.name for w in cfg.webhook] == [None, "ops"]
    assert cfg.compensation.mode == "model"
    # integers are accepted where the contract has numbers
    assert cfg.actuator_defaults() == {"plant-1/stack.3": {
        "site": "plant-1", "actuator": "stack.3", "kind": "stack", "capacitance_f": 2.2e-6,
        "max_temp_c": 80.0, "curie_c": 320.0}}
    assert cfg.models_config()["state"] == {"cold_rise_c": 1.0}
    assert cfg.rules["overheating"]["for_s"] == 2.0


def test_command_line_endpoints_replace_the_files(tmp_path):
    p = write(tmp_path, '[zenoh]\nlisten = ["tcp/127.0.0.1:7500"]\nconnect = ["tcp/127.0.0.1:7600"]\n')
    cfg = load_config(p, listen=["tcp/127.0.0.1:7501"])
    assert cfg.zenoh.listen == ["tcp/127.0.0.1:7501"] and cfg.zenoh.connect == ["tcp/127.0.0.1:7600"]


def test_unknown_key(tmp_path):
    p = write(tmp_path, '[zenoh]\nlisten = ["tcp/127.0.0.1:7447"]\nlisen = []\n')
    assert error_of(p) == f"{p}: zenoh.lisen: unknown key"


def test_unknown_section_and_actuator_field(tmp_path):
    p = write(tmp_path, "[zenho]\nmode = 'router'\n")
    assert error_of(p) == f"{p}: zenho: unknown key"
    p = write(tmp_path, '[actuators."s/a"]\nmax_temp_c = 80\ncolor = "red"\n')
    assert error_of(p) == f'{p}: actuators."s/a".color: unknown key'


def test_wrong_types(tmp_path):
    p = write(tmp_path, "[state]\ndir = 3\n")
    assert error_of(p) == f"{p}: state.dir: input should be a valid string, got 3 (int)"
    p = write(tmp_path, '[actuators."s/a"]\nmax_temp_c = "80"\n')
    msg = error_of(p)
    assert msg.startswith(f'{p}: actuators."s/a".max_temp_c: ') and "'80'" in msg
    p = write(tmp_path, '[compensation]\nenabled = "yes"\n')
    assert error_of(p).startswith(f"{p}: compensation.enabled: input should be a valid boolean")
    p = write(tmp_path, '[zenoh]\nlisten = "tcp/127.0.0.1:7447"\n')
    assert error_of(p).startswith(f"{p}: zenoh.listen: input should be a valid list")
    p = write(tmp_path, '[zenoh]\nmode = "bridge"\n')
    assert error_of(p).startswith(f"{p}: zenoh.mode: input should be 'router', 'peer' or 'client'")
    p = write(tmp_path, '[actuators."s/a"]\ncapacitance_f = -1e-6\n')
    assert "capacitance_f" in error_of(p)


@pytest.mark.parametrize("ep, why", [
    ("tcp/127.0.0.1", "is not an endpoint (proto/host:port)"),
    ("tcp/localhost", "is not an endpoint (proto/host:port)"),
    ("tcp/127.0.0.1:70000", "is not an endpoint (proto/host:port)"),
    ("127.0.0.1:7447", "is not an endpoint (proto/host:port)"),
    ("tpc/127.0.0.1:7447", "has unknown protocol 'tpc'"),
])
def test_bad_endpoints(tmp_path, ep, why):
    p = write(tmp_path, f'[zenoh]\nconnect = ["tcp/127.0.0.1:7447", "{ep}"]\n')
    assert error_of(p) == f"{p}: zenoh.connect[1]: {ep!r} {why}" + (
        " (one of tcp, udp, tls, quic, ws, unixsock-stream)" if "protocol" in why else "")


def test_bad_endpoint_on_the_command_line_is_named_so(tmp_path):
    assert error_of(None, listen=["tcp/localhost"]) == \
        "<command line>: zenoh.listen[0]: 'tcp/localhost' is not an endpoint (proto/host:port)"


@pytest.mark.parametrize("name", ["bad site/a", "s", "s/a/b", "s/" + "x" * 65, "/a"])
def test_bad_actuator_names(tmp_path, name):
    p = write(tmp_path, f'[actuators."{name}"]\nmax_temp_c = 80\n')
    assert error_of(p).startswith(f'{p}: actuators."{name}": ')


def test_cross_field_checks_name_their_key(tmp_path):
    p = write(tmp_path, '[zenoh]\nmode = "client"\n')
    assert error_of(p).startswith(f"{p}: zenoh.connect: a client needs")
    p = write(tmp_path, '[[webhook]]\nurl = "http://127.0.0.1:9/h"\nsecret = "a"\nsecret_file = "b"\n')
    assert error_of(p) == f"{p}: webhook[0].secret_file: give one of secret, secret_file and secret_env"
    p = write(tmp_path, '[[webhook]]\nsecret = "a"\n')
    assert error_of(p) == f"{p}: webhook[0].url: required key is missing"
    p = write(tmp_path, '[[webhook]]\nurl = "http://127.0.0.1:9/h"\n')
    assert error_of(p).startswith(f"{p}: webhook[0].secret: a secret, secret_file or secret_env is required")
    p = write(tmp_path, '[[alertmanager]]\nurl = "ftp://x"\n')
    assert error_of(p).startswith(f"{p}: alertmanager[0].url: 'ftp://x' is not an http")


def test_bad_http_listen_and_prefix(tmp_path):
    p = write(tmp_path, '[http]\nlisten = "8321"\n')
    assert error_of(p).startswith(f"{p}: http.listen: '8321' is not host:port")
    p = write(tmp_path, '[zenoh]\nprefix = "piezo/**"\n')
    assert error_of(p).startswith(f"{p}: zenoh.prefix: 'piezo/**' is not a key-expression prefix")


def test_unreadable_and_malformed_files(tmp_path):
    missing = tmp_path / "nope.toml"
    assert error_of(missing) == f"{missing}: cannot read: No such file or directory"
    p = write(tmp_path, "[zenoh\nmode = 1\n")
    assert error_of(p).startswith(f"{p}: TOML syntax error: ")


def test_delivery_settings_checked_at_start_up(tmp_path):
    missing = tmp_path / "no-secret"
    p = write(tmp_path, f'[[webhook]]\nurl = "http://127.0.0.1:9/h"\nsecret_file = "{missing}"\n')
    assert error_of(p) == f"{p}: webhook[0].secret_file: cannot read '{missing}': No such file or directory"
    p = write(tmp_path, '[[webhook]]\nurl = "http://127.0.0.1:9/h"\nsecret = "whsec_%%%"\n')
    assert error_of(p).startswith(f"{p}: webhook[0]: ")
    p = write(tmp_path, f'[[webhook]]\nurl = "http://127.0.0.1:9/h"\nsecret = "{SECRET}"\n'
                        f'[[webhook]]\nurl = "http://127.0.0.1:9/h"\nsecret = "{SECRET}"\n')
    assert error_of(p).startswith(f"{p}: webhook[1].name: endpoint name 'http://127.0.0.1:9/h' is already used by webhook[0]")
    p = write(tmp_path, '[[webhook]]\nurl = "http://127.0.0.1:9/h"\nsecret = "x"\ngroup_by = "site"\n')
    assert error_of(p).startswith(f"{p}: webhook[0].group_by: input should be a valid list")


def test_shipped_example_is_valid(monkeypatch):
    import pathlib

    import piezowatch.deploy
    example = pathlib.Path(piezowatch.deploy.__file__).parent / "example.toml"
    assert "whsec_" not in example.read_text().replace('"whsec_$(', "")   # no secret in the example
    monkeypatch.setenv("PIEZOWATCH_OPS_SECRET", SECRET)
    cfg = load_config(example)
    assert cfg.zenoh.listen == ["tcp/127.0.0.1:7447"] and cfg.http.token is None
    assert [w.name for w in cfg.webhook] == ["ops"]
    assert cfg.actuator_defaults()["plant-1/stack-01"]["max_temp_c"] == 80.0


def test_compensation_section_reaches_the_pipeline(tmp_path):
    p = write(tmp_path, """
[compensation]
enabled = true
mode = "ipp"
fallback = "nominal"
min_scale = 0.6
max_scale = 1.05
timeout_s = 2
fault_rules = ["broken_wire"]
[compensation.actuators."s/a"]
enabled = false
[actuators."s/b"]
compensation = false
[models.state]
cold_rise_c = 1
""")
    cfg = load_config(p)
    m = cfg.models_config()
    assert m["state"] == {"cold_rise_c": 1.0}
    assert m["compensation"] == {"enabled": True, "mode": "ipp", "fallback": "nominal", "min_scale": 0.6,
                                 "max_scale": 1.05, "timeout_s": 2.0, "fault_rules": ["broken_wire"],
                                 "actuators": {"s/a": {"enabled": False}}}
    assert cfg.actuator_defaults()["s/b"]["compensation"] is False
    assert load_config(None).models_config() == {"compensation": {"enabled": False, "mode": "ipp"}}
    p = write(tmp_path, "[compensation]\nmin_scale = 1.2\n")
    assert error_of(p).startswith(f"{p}: compensation.min_scale: the scale bounds must satisfy")
    p = write(tmp_path, '[compensation]\nfallback = "off"\n')
    assert error_of(p).startswith(f"{p}: compensation.fallback: input should be 'hold' or 'nominal'")


@pytest.mark.parametrize("toml, message", [
    ("[models.impacts]\nk_sigmaa = 5.0\n", "models.impacts.k_sigmaa: unknown key"),
    ("[models.impact]\nk_sigma = 5.0\n", "models.impact: unknown key"),
    ('[models.state]\nmode = "magic"\n', "models.state.mode: input should be 'capacitance' or 'thesis'"),
    ("[models.faults]\nsaturation_frac = 1.5\n", "models.faults.saturation_frac: input should be less than 1"),
    ("[models.faults]\ncap_step_threshold_frac = 0.01\n", "models.faults.cap_step_threshold_frac: input should be less than 0"),
    ("[models.insulation]\nstep_fracc = 0.2\n", "models.insulation.step_fracc: unknown key"),
    ("[models.diagnostics]\nsnr_min = 5.0\n", "models.diagnostics: unknown key"),
    ("[models.features]\nmains_hz = []\n", "models.features.mains_hz: "),
])
def test_a_bad_model_parameter_is_named(tmp_path, toml, message):
    # A stage reads its section with defaults for what is missing: a misspelt key would be no
    # setting at all, silently. Each [models.<stage>] is checked like the other sections.
    p = write(tmp_path, toml)
    text = error_of(p)
    # an unknown key's message is all of it; a bad value's goes on to quote the value
    assert text == f"{p}: {message}" if message.endswith("unknown key") else text.startswith(f"{p}: {message}")


def test_model_sections_hold_the_keys_their_stages_read():
    from piezowatch.models import impacts
    from piezowatch.monitor.config import ImpactsConfig
    assert set(ImpactsConfig.model_fields) == set(impacts.DEFAULTS)


def test_fault_signal_sections_hold_exactly_their_stages_keys():
    # A key added to a stage's DEFAULTS and not to its section (or the other way round) is a
    # parameter nobody can set, or a setting nobody reads.
    from piezowatch.models import faults, insulation, stroke
    from piezowatch.monitor.config import FaultsConfig, InsulationConfig, StrokeConfig
    for module, section in ((insulation, InsulationConfig), (stroke, StrokeConfig), (faults, FaultsConfig)):
        assert set(section.model_fields) == set(module.DEFAULTS), module.__name__


def test_model_sections_reach_the_stages(tmp_path):
    p = write(tmp_path, """
[models.features]
mains_hz = [60]
[models.insulation]
learn_windows = 8
step_frac = 0.15
[models.faults]
coercive_voltage_v = 60
[models.impacts]
k_sigma = 5
dropout_guard_s = 0.003
""")
    m = load_config(p).models_config()
    assert m["features"] == {"mains_hz": [60.0]}
    assert m["insulation"] == {"learn_windows": 8, "step_frac": 0.15}
    assert m["faults"] == {"coercive_voltage_v": 60.0}
    assert m["impacts"] == {"k_sigma": 5.0, "dropout_guard_s": 0.003}
    # The stages take them: the pipeline's context hands each its section.
    from piezowatch.models.faults import FaultsStage
    from piezowatch.models.insulation import InsulationStage
    from piezowatch.monitor.pipeline import Fleet
    stages = Fleet(models_config=m, stage_names=["features", "state", "insulation", "stroke", "faults"]).pipeline("s", "a").stages
    ins = next(s for s in stages if isinstance(s, InsulationStage))
    assert (ins.cfg["learn_windows"], ins.cfg["step_frac"], ins.cfg["median_windows"]) == (8, 0.15, 5)
    assert next(s for s in stages if isinstance(s, FaultsStage)).cfg["coercive_voltage_v"] == 60.0
    from piezowatch.models.impacts import ImpactStage
    fleet = Fleet(models_config=m)
    stage = next(s for s in fleet.pipeline("s", "a").stages if isinstance(s, ImpactStage))
    assert stage.config == {"k_sigma": 5.0, "dropout_guard_s": 0.003}


def test_rules_compiled_at_start_up(tmp_path):
    p = write(tmp_path, '[rules.overheating]\nfor = "10s"\n[rules.mine]\nexpr = "ipp_a > 0.3"\nseverity = "warning"\n')
    assert load_config(p).rules["mine"]["expr"] == "ipp_a > 0.3"
    p = write(tmp_path, '[rules.overheating]\nfro = "10s"\n')
    msg = error_of(p)
    assert msg.startswith(f"{p}: rules: rule 'overheating': ") and "fro" in msg
    p = write(tmp_path, '[rules.mine]\nexpr = "ipp_a >"\n')
    assert error_of(p).startswith(f"{p}: rules: rule 'mine': ")
    p = write(tmp_path, '[rules.actuators."s/a".wear]\nseverity = "fatal"\n')
    assert error_of(p).startswith(f'{p}: rules.actuators."s/a": rule \'wear\': severity must be one of')


def test_diagnostics_descriptor_fields_per_actuator_reach_the_descriptor():
    from piezowatch.models.descriptor import Descriptor
    cfg = load_config(None, overrides={"actuators": {"s/a": {"coercive_voltage_v": 60.0, "driver_current_limit_a": 0.5}}})
    d = Descriptor.merge(cfg.actuator_defaults()["s/a"])
    assert d.extra == {"coercive_voltage_v": 60.0, "driver_current_limit_a": 0.5}
    with pytest.raises(ConfigError, match="driver_current_limit_a"):
        load_config(None, overrides={"actuators": {"s/a": {"driver_current_limit_a": -1.0}}})


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_non_finite_numbers_are_refused(tmp_path, value):
    # TOML has nan and inf; a NaN overheating limit would never compare true.
    p = write(tmp_path, f'[actuators."s/a"]\nmax_temp_c = {value}\n')
    assert 'actuators."s/a".max_temp_c' in error_of(p)
