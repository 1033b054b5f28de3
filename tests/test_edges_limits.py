"""The physical limits of the voltage, residual and clock options, on both sides of each bound: the bound itself
(or the value just inside it) accepted, the value just outside refused with a message naming the option."""

import pytest

from maghand.cli import estimate, live, record

LIVE = ["--port", "/dev/null"]
ESTIMATE = ["--recording", "r.h5", "--out", "o.h5"]
SERVER = ["server", "--token", "t", "--im3d", "socket://127.0.0.1:9", "--optitrack", "127.0.0.1:9"]

CASES = [
    # (parser, fixed arguments, option, accepted, refused, attribute)
    (live, LIVE, "--noise-v", "1000", "1000.001", "noise_v"),
    (live, LIVE, "--noise-v", "1e-9", "0", "noise_v"),
    (live, LIVE, "--saturation-v", "1000", "1e308", "saturation_v"),
    (live, LIVE, "--min-signal-v", "0", "-1e-9", "min_signal_v"),
    (live, LIVE, "--min-signal-v", "1000", "1e308", "min_signal_v"),
    (live, LIVE, "--residual-threshold", "1e6", "1.000001e6", "residual_threshold"),
    (live, LIVE, "--residual-threshold", "1e-9", "0", "residual_threshold"),
    (estimate, ESTIMATE, "--noise-v", "1000", "1e308", "noise_v"),
    (estimate, ESTIMATE, "--residual-threshold", "1e6", "1e308", "residual_threshold"),
    (record, SERVER, "--clock-offset", "86400", "86400.5", "clock_offset"),
    (record, SERVER, "--clock-offset", "-86400", "-86400.5", "clock_offset"),
    (record, SERVER, "--send-timeout", "3600", "3600.5", "send_timeout"),
    (record, SERVER, "--send-timeout", "1e-3", "0", "send_timeout"),
]


@pytest.mark.parametrize(("module", "fixed", "name", "accepted", "refused", "attr"), CASES)
def test_a_limit_accepts_its_bound_and_refuses_beyond(module, fixed, name, accepted, refused, attr, capsys):
    parser = module.build_parser()
    args = parser.parse_args([*fixed, name, accepted])
    assert getattr(args, attr) == pytest.approx(float(accepted))
    with pytest.raises(SystemExit) as exit_info:
        parser.parse_args([*fixed, name, refused])
    assert exit_info.value.code == 2
    assert name in capsys.readouterr().err
