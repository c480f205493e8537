import pytest

from jaxdea import units


@pytest.mark.parametrize(
    "text, dim, value",
    [
        ("107.4mmHg", "pressure", 107.4 * 133.322387415),
        ("5kV", "voltage", 5000.0),
        ("1.95cm", "length", 0.0195),
        ("20ms", "time", 0.02),
        ("10s", "time", 10.0),
        ("1kHz", "frequency", 1000.0),
        ("10%", "fraction", 0.1),
        ("-3.5e2 Pa", "pressure", -350.0),
        ("0.3s", None, 0.3),
    ],
)
def test_parse(text, dim, value):
    assert units.parse(text, dim) == pytest.approx(value, rel=1e-15)


def test_mmhg_exact():
    assert units.MMHG == 133.322387415


@pytest.mark.parametrize("text", ["5parsec", "5", "kV", "five kV", "1e999V"])
def test_bad_units_say_what_is_allowed(text):
    with pytest.raises(units.UnitError) as e:
        units.parse(text, "voltage")
    assert repr(text) in str(e.value) or text in str(e.value)
    if text != "1e999V":
        assert "kV" in str(e.value)


def test_wrong_dimension():
    with pytest.raises(units.UnitError, match="is a length, but a voltage"):
        units.parse("5cm", "voltage")


def test_format_round_trip():
    for value, dim in [(14318.824408371, "pressure"), (5000.0, "voltage"), (0.0195, "length")]:
        assert units.parse(units.format(value, dim, digits=17), dim) == pytest.approx(value, rel=1e-15)
    assert units.format(107.4 * units.MMHG, "pressure") == "107.4mmHg"
