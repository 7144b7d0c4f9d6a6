"""The compiled G-code reader and writer (``arxeld/gcode/_text.c``) against their numpy and
Python twins and against Python's own float() and %-format: the same commands, words and
values from any text, and the same bytes from any numbers."""

import random
import shutil
import subprocess
import sys

import numpy as np
import pytest

from arxeld.design.toolpath import _move_lines
from arxeld.gcode import text
from arxeld.gcode.replay import _commands

pytestmark = pytest.mark.skipif(not text.available(), reason="the compiled G-code text was not built")

# Pieces of G-code, well and badly formed: loose spacing, lower case, line numbers and
# checksums, numbers without digits after the point or before it, signs alone, two points,
# exponents (which G-code has not: E is a word), long and very precise numbers, stray bytes.
PIECES = ["G1", "G0", "g1", "G01", "G1.0", "G1.5", "G28", "G92", "G4", "G90", "G91", "M82", "M83", "M104", "G1082",
          "G-1", "M-5", "T0", "N12", "*71", "X10", "Y-3.25", "Z0.4", "E1.5e3", "F1800", "P250", "S1", "X 12.5",
          "Y\t-0.5", "Z.5", "E-.25", "X+3", "X-", "Y+", "Z1.", "X1.2.3", "X0001.5000", "E12345678901234567890",
          "X0.1234567890123456789012345", "Y-0.000000000000000000000001", "Z99999999999999999.5", "X-0", "x7",
          "; a comment X9 E9", ";", "(paren)", "\r", "\t", " ", "  ", "\x00", "\xff", "#", "XYZ1", "G1X5Y6", "E"]


def _text(rng: random.Random, lines: int) -> bytes:
    out = []
    for _ in range(lines):
        out.append("".join(rng.choice(PIECES) + rng.choice(["", " ", " ", "\t"]) for _ in range(rng.randint(0, 7))))
    return "\n".join(out).encode("latin-1")


def test_an_empty_chunk_is_empty_text_in_both_writers():
    fields = (np.zeros(0, bool), *[np.zeros(0)] * 4, np.zeros(0, np.int64), np.zeros(0), *[np.zeros(0, np.int64)] * 3,
              np.zeros(0, bool), np.zeros(0, np.int64), np.zeros(0, bool), np.zeros(0, bool), 1.0)
    assert text.move_lines(*fields) == b"" and _move_lines(*fields) == ""


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and np.array_equal(a, b, equal_nan=True) and np.array_equal(np.signbit(a), np.signbit(b))


@pytest.mark.parametrize("seed", range(40))
def test_the_compiled_reader_reads_every_text_as_numpy_does(seed):
    raw = _text(random.Random(seed), 200)
    code, line, words = text.commands(raw)
    n_code, n_line, n_words = _commands(raw)
    keep = n_code >= 0
    assert len(code) > 10  # the fixture holds commands, not only noise
    assert _same(code, n_code[keep]) and np.array_equal(line, n_line[keep])
    for w in text.WORDS:
        assert _same(words[w], n_words[w][keep]), w


@pytest.mark.parametrize("seed", range(20))
def test_the_compiled_reader_reads_random_bytes_as_numpy_does(seed):
    """Any byte at all, and the bytes of G-code words shuffled (numbers such as "1-2" made
    numpy's fast path raise before it fell back to the expression)."""
    rng = np.random.default_rng(seed)
    alpha = np.frombuffer(b"GMXYZEFPSgxyz0123456789.+- \t\n;\r*N", np.uint8)
    for raw in (rng.integers(0, 256, 4000, dtype=np.uint8).tobytes(), alpha[rng.integers(0, len(alpha), 4000)].tobytes()):
        code, line, words = text.commands(raw)
        n_code, n_line, n_words = _commands(raw)
        keep = n_code >= 0
        assert _same(code, n_code[keep]) and np.array_equal(line, n_line[keep])
        assert all(_same(words[w], n_words[w][keep]) for w in text.WORDS)


def test_the_reader_takes_numbers_as_python_does_and_g_codes_over_999_are_not_m_codes():
    numbers = ["12345678901234567890", "0.1234567890123456789012345", "-.5", "+3", "1.", "007", "-0",
               "0.30000000000000004", "9007199254740993", "123456789012345.6", "1" * 400 + ".5"]
    raw = "".join(f"G1 X{v}\n" for v in numbers).encode() + b"G1082\nM82\n"
    code, line, words = text.commands(raw)
    expect = [float(v[:-1] if v.endswith(".") else v) for v in numbers]
    assert words["X"][:len(numbers)].tolist() == expect
    assert np.signbit(words["X"][numbers.index("-0")])
    assert code.tolist() == [1.0] * len(numbers) + [1082.0] and line[-1] == len(numbers) + 1  # G1082 is no command


TIES = [0.0625, 1.0625, -1.0625, 0.5e-3, 2.5e-3, 0.0078125, 1e-5 * 0.5, 3.5e-5, 123.0005, 0.00015625]


def _values(rng: np.random.Generator, n: int) -> np.ndarray:
    v = np.concatenate([rng.uniform(-300, 300, n), np.round(rng.uniform(-300, 300, n), 3),
                        np.round(rng.uniform(-300, 300, n), 4) + 5e-4, rng.uniform(-1e-3, 1e-3, n),
                        TIES, np.nextafter(TIES, np.inf), np.nextafter(TIES, -np.inf),
                        [0.0, -0.0, 1e17, -1e17, 4.5e15, 1e300, -1e300, 5e-324, np.inf, -np.inf, np.nan]])
    return rng.permutation(v)


@pytest.mark.parametrize("seed", range(5))
def test_the_compiled_writer_writes_what_python_writes_byte_for_byte(seed):
    rng = np.random.default_rng(seed)
    x = _values(rng, 2000)
    n = len(x)
    fields = (rng.random(n) < 0.4, x, _values(rng, 2000), _values(rng, 2000), _values(rng, 2000) * 100,
              rng.integers(-10**12, 10**12, n), np.where(rng.random(n) < 0.1, _values(rng, 2000), np.nan),
              np.where(rng.random(n) < 0.3, rng.integers(0, 10**6, n), -1), rng.integers(0, 5, n),
              rng.integers(-1, 9, n), rng.random(n) < 0.1, np.where(rng.random(n) < 0.2, rng.integers(0, 900, n), 0),
              rng.random(n) < 0.1, rng.random(n) < 0.1, float(rng.uniform(0, 3)))
    compiled = text.move_lines(*fields)
    python = _move_lines(*fields)
    assert compiled.decode("ascii") == python
    assert b"-0.000" in compiled and b"1e+300" not in compiled and b"nan" in compiled  # the hard cases were there


LOCALE_CHECK = r"""
import locale, sys
import numpy as np
from arxeld.design.toolpath import _move_lines
from arxeld.gcode import text
from arxeld.gcode.replay import _commands
locale.setlocale(locale.LC_ALL, "de_DE.UTF-8")
assert locale.localeconv()["decimal_point"] == ","
v = np.array([10.0625, 1e17, 2.5e-3])  # ties and a large value: the C writer hands these to printf
one = np.ones(3)
fields = (one < 0, v, v, v, v, np.ones(3, np.int64), v, -np.ones(3, np.int64), one.astype(np.int64),
          one.astype(np.int64), one > 0, np.zeros(3, np.int64), one > 0, one > 0, 0.5)
assert text.move_lines(*fields).decode() == _move_lines(*fields), text.move_lines(*fields)
raw = b"G1 Y0.12345678901234567 X123456789012345678.25\n"  # too many digits: strtod reads these
code, line, words = text.commands(raw)
want = _commands(raw)[2]
assert words["Y"].tolist() == want["Y"].tolist() == [0.12345678901234567], words["Y"]
assert words["X"].tolist() == want["X"].tolist()
print("ok")
"""


def test_numbers_are_read_and_written_with_a_point_under_a_comma_locale(tmp_path):
    """Another library in the process may set a locale whose decimal point is a comma (as
    matplotlib may); printf and strtod follow it, Python's float() and %-format do not."""
    if shutil.which("localedef") is None:
        pytest.skip("no localedef to build a comma locale with")
    built = subprocess.run(["localedef", "-i", "de_DE", "-f", "UTF-8", str(tmp_path / "de_DE.UTF-8")],
                           capture_output=True, text=True)
    if not (tmp_path / "de_DE.UTF-8").exists():
        pytest.skip(f"localedef could not build de_DE: {built.stderr.strip()[:200]}")
    run = subprocess.run([sys.executable, "-c", LOCALE_CHECK], capture_output=True, text=True,
                         env={"LOCPATH": str(tmp_path), "PATH": "/usr/bin:/bin"}, timeout=60)
    assert run.returncode == 0 and run.stdout.strip() == "ok", run.stderr[-2000:]
