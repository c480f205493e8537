import numpy as np
import pytest

import jaxdea
from jaxdea import OverwriteError, RecordError

GOOD = """# jaxdea-record: 1
# campaign: theta2-step
# sample_rate_hz: 1000
time_s,pressure_Pa,voltage_V,radius_m,current_A
0.000,14323.1,0.0,0.0185000,0.0
0.001,14323.1,250.0,0.0185001,1.2e-3
0.002,14323.0,500.0,0.0185004,2.1e-3
"""


def write(tmp_path, text, name="r.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_read_good(tmp_path):
    rec = jaxdea.read_record(write(tmp_path, GOOD))
    assert rec.metadata["campaign"] == "theta2-step"
    np.testing.assert_array_equal(rec.voltage, [0.0, 250.0, 500.0])
    assert rec.has("current_A") and not rec.has("reference_m")


def test_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(0)
    cols = {"time_s": np.arange(50) / 1e3, "pressure_Pa": 14000 + rng.normal(size=50),
            "voltage_V": rng.uniform(0, 5000, 50), "radius_m": 0.0185 + 1e-4 * rng.normal(size=50),
            "current_A": 1e-3 * rng.normal(size=50), "extra_col": rng.normal(size=50)}
    rec = jaxdea.Record(cols, {"tube": "rig-A"})
    path = tmp_path / "rt.csv"
    jaxdea.write_record(path, rec)
    back = jaxdea.read_record(path)
    assert list(back.columns) == list(cols)
    for k in cols:
        np.testing.assert_array_equal(back[k], cols[k])
    assert back.metadata["tube"] == "rig-A"
    with pytest.raises(OverwriteError):
        jaxdea.write_record(path, rec)
    jaxdea.write_record(path, rec, overwrite=True)


@pytest.mark.parametrize(
    "text, match",
    [
        (GOOD.replace(",radius_m", ",radius_x"), r"line 4: missing required column\(s\) radius_m"),
        (GOOD.replace("0.002,14323.0", "0.001,14323.0"), "line 7: time_s .* does not increase"),
        (GOOD.replace("250.0", "nan"), "line 6: voltage_V = nan is not finite"),
        (GOOD.replace("0.0185004", "1.85004"), "line 7: radius_m .* cm"),
        (GOOD.replace("250.0", "0.25").replace("500.0", "0.5"), "looks like kV"),
        (GOOD.replace("1.2e-3", "1.2e-3,7"), "line 6: 6 values for 5 columns"),
        (GOOD.replace("14323.1,250.0", "14323.1,abc"), "line 6: voltage_V = 'abc' is not a number"),
        ("# campaign x\n", "metadata must be"),
        ("# a: b\n", "no header"),
        (GOOD.replace("current_A", "time_s"), "appears twice"),
    ],
)
def test_malformed_records_name_file_line_problem(tmp_path, text, match):
    p = write(tmp_path, text, "bad.csv")
    with pytest.raises(RecordError, match=match) as e:
        jaxdea.read_record(p)
    assert str(p) in str(e.value) and "np.float64" not in str(e.value) and "\n" not in str(e.value)


def test_lab_export_variants(tmp_path):
    text = ("time_s;pressure_Pa;voltage_V;radius_m\n"
            "0,000;14323,1;0,0;1,850\n0,001;14323,1;0,25;1,851\n")
    p = write(tmp_path, text)
    with pytest.raises(RecordError):
        jaxdea.read_record(p, sep=";", decimal=",")  # cm and kV, not declared
    rec = jaxdea.read_record(p, sep=";", decimal=",", units={"radius_m": "cm", "voltage_V": "kV"})
    np.testing.assert_allclose(rec.radius, [0.0185, 0.01851])
    np.testing.assert_allclose(rec.voltage, [0.0, 250.0])


def test_lab_export_with_own_header_names(tmp_path):
    text = ("# exported by: LabVIEW\nt [s];p [mmHg];U [kV];R [mm];I [uA]\n0,0;107,4;0,0;18,50;0,0\n"
            "0,001;107,4;0,25;18,51;12,5\n")
    p = write(tmp_path, text)
    rename = {"t [s]": "time_s", "p [mmHg]": "pressure_Pa", "U [kV]": "voltage_V", "R [mm]": "radius_m",
              "I [uA]": "current_A"}
    rec = jaxdea.read_record(p, sep=";", decimal=",", rename=rename,
                             units={"pressure_Pa": "mmHg", "voltage_V": "kV", "radius_m": "mm", "current_A": "uA"})
    np.testing.assert_allclose(rec.radius, [0.0185, 0.01851])
    np.testing.assert_allclose(rec.pressure, [107.4 * jaxdea.units.MMHG] * 2)
    np.testing.assert_allclose(rec.current, [0.0, 12.5e-6])
    assert rec.metadata["exported by"] == "LabVIEW"
    with pytest.raises(RecordError, match="line 2: rename names column 'R'"):
        jaxdea.read_record(p, sep=";", rename={"R": "radius_m"})


def test_missing_file(tmp_path):
    with pytest.raises(RecordError, match="no such record"):
        jaxdea.read_record(tmp_path / "nope.csv")


def test_excel_encodings(tmp_path):
    """Excel's "CSV UTF-8" starts with a byte-order mark: read as if it had none. Its plain
    "CSV" on Windows is cp1252: refused at the first foreign byte with the line and the
    encoding to give, then read with it."""
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + GOOD.encode())
    rec = jaxdea.read_record(bom)
    assert rec.metadata["campaign"] == "theta2-step"
    np.testing.assert_array_equal(rec.voltage, [0.0, 250.0, 500.0])
    latin = tmp_path / "latin.csv"
    latin.write_bytes(GOOD.replace("# sample_rate_hz: 1000", "# operator: J. M\u00fcller").encode("cp1252"))
    with pytest.raises(RecordError, match=r"latin.csv: line 3: byte b'\\xfc' is not UTF-8.*encoding='cp1252'"):
        jaxdea.read_record(latin)
    assert jaxdea.read_record(latin, encoding="cp1252").metadata["operator"] == "J. M\u00fcller"
    with pytest.raises(RecordError, match="is a folder"):
        jaxdea.read_record(tmp_path)


def test_magnitude_checks_yield_to_given_units_and_never_discard_a_written_run(tmp_path):
    """A genuine 15 V record reads once its units are named; writing it only warns."""
    low = GOOD.replace("250.0", "7.5").replace("500.0", "15.0")
    p = write(tmp_path, low, "low.csv")
    with pytest.raises(RecordError, match="looks like kV"):
        jaxdea.read_record(p)
    rec = jaxdea.read_record(p, units={"voltage_V": "V"})
    np.testing.assert_array_equal(rec.voltage, [0.0, 7.5, 15.0])
    with pytest.warns(RuntimeWarning, match="looks like kV"):
        jaxdea.write_record(tmp_path / "out.csv", rec)
    np.testing.assert_array_equal(jaxdea.read_record(tmp_path / "out.csv", units={"voltage_V": "V"}).voltage,
                                  rec.voltage)
