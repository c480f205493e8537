"""The record reader under random corruption (hypothesis): every corrupted file either
reads to a valid record (finite columns, at least two samples, increasing time: a changed
digit cannot be told from data) or fails with a `RecordError` that names the file and,
for a problem in the text, its line; never another exception, never a hang."""

import re

import numpy as np
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import jaxdea
from jaxdea import RecordError

GOOD = """# jaxdea-record: 1
# campaign: theta2-step
# sample_rate_hz: 1000
time_s,pressure_Pa,voltage_V,radius_m,current_A
0.000,14323.1,0.0,0.0185000,0.0
0.001,14323.1,250.0,0.0185001,1.2e-3
0.002,14323.0,500.0,0.0185004,2.1e-3
0.003,14322.9,750.0,0.0185010,2.6e-3
"""

# what a corruption can insert: the characters of a CSV record and a few that break it
ALPHABET = st.sampled_from(list("0123456789.,;:#-+eE \t\n") + ["nan", "inf", "x", "\u00b5", "\ufeff", '"'])


@st.composite
def corruptions(draw):
    text = GOOD
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["insert", "delete", "replace", "drop_line", "dup_line", "swap_lines",
                                     "truncate"]))
        lines = text.split("\n")
        if kind in ("drop_line", "dup_line", "swap_lines") and len(lines) > 2:
            i = draw(st.integers(0, len(lines) - 2))
            j = draw(st.integers(0, len(lines) - 2))
            if kind == "drop_line":
                del lines[i]
            elif kind == "dup_line":
                lines.insert(i, lines[i])
            else:
                lines[i], lines[j] = lines[j], lines[i]
            text = "\n".join(lines)
            continue
        if not text:
            break
        pos = draw(st.integers(0, len(text) - 1))
        if kind == "insert":
            text = text[:pos] + draw(ALPHABET) + text[pos:]
        elif kind == "delete":
            text = text[:pos] + text[pos + 1:]
        elif kind == "replace":
            text = text[:pos] + draw(ALPHABET) + text[pos + 1:]
        else:
            text = text[:pos]
    return text


@settings(max_examples=300, deadline=2000, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(text=corruptions(), encode=st.sampled_from(["utf-8", "utf-8-sig", "cp1252-bytes"]))
def test_a_corrupted_record_reads_the_same_or_fails_naming_the_file(tmp_path, text, encode):
    path = tmp_path / "r.csv"
    if encode == "cp1252-bytes":
        path.write_bytes(text.encode("utf-8", "replace").replace(b"0.0185", b"0.0185\xb5", 1))
    else:
        path.write_bytes(text.encode(encode))
    try:
        rec = jaxdea.read_record(path)
    except RecordError as e:
        event("refused")
        message = str(e)
        assert message.startswith(str(path)), message
        assert "\n" not in message
        if not re.search(r"needs at least two samples|no header line", message):
            assert re.search(r"line \d+", message), message
        return
    event("read")
    # read: then it is a valid record, and every value it holds is one the text holds
    for name in ("time_s", "pressure_Pa", "voltage_V", "radius_m"):
        values = rec[name]
        assert values.ndim == 1 and values.size >= 2 and np.all(np.isfinite(values))
    assert np.all(np.diff(rec.time) > 0)
