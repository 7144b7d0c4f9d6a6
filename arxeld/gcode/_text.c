/* G-code text read and written in C: the words of each command (arxeld.gcode.replay) and
 * the lines of each move (arxeld.design.toolpath.gcode_chunks).
 *
 * Why C: a plan of 10^5 arxels writes and reads back 3.5 million lines. numpy tokenises a
 * chunk at once but needs a dozen passes over it (upper case, comments, letters, numbers,
 * lines), and Python's %-format writes one line per call; each costs about 1.3 µs a line,
 * a quarter of the plan. Here each is one pass.
 *
 * Both produce exactly what their numpy twins produce (tests/test_gcode_text.py holds
 * them to it, byte for byte): words follow the regular expression of replay._TOKEN,
 * numbers are read correctly rounded as Python's float() reads them, and written
 * correctly rounded as Python's "%.3f" writes them, with a point whatever the locale.
 * Loaded with ctypes; the module init below only makes the file an importable extension,
 * so that setuptools builds it and importlib finds its path.
 */
#define _GNU_SOURCE /* strtod_l, newlocale, uselocale */
#include <Python.h>
#include <locale.h>
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static const char WORDS[] = "XYZEFPS"; /* replay's parameter words, in the order of the output rows */

/* The "C" numeric locale: strtod and printf follow the process's LC_NUMERIC, which another
 * library may set to one with a decimal comma; Python's float() and %-format never do. */
static locale_t C_NUMERIC = (locale_t)0;

__attribute__((constructor)) static void make_c_numeric(void) {  /* at load, before any thread calls */
    C_NUMERIC = newlocale(LC_NUMERIC_MASK, "C", (locale_t)0);
}

static int is_digit(uint8_t c) { return c >= '0' && c <= '9'; }

static const double POW10[23] = {1e0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9, 1e10, 1e11,
                                 1e12, 1e13, 1e14, 1e15, 1e16, 1e17, 1e18, 1e19, 1e20, 1e21, 1e22};

/* The number `[-+]?\d*\.?\d+` at s[j..n) (the longest, as the regular expression takes it):
 * its end, or -1 when there is none. Its value is correctly rounded: exactly one division
 * of two exact doubles where the digits allow (at most 15 significant, 22 after the
 * point), strtod otherwise. */
static int64_t number(const uint8_t *s, int64_t j, int64_t n, double *value) {
    int64_t k = j;
    int negative = 0;
    if (k < n && (s[k] == '+' || s[k] == '-')) negative = s[k++] == '-';
    int64_t int_from = k;
    while (k < n && is_digit(s[k])) k++;
    int64_t int_to = k, frac_from = k, frac_to = k;
    if (k + 1 < n && s[k] == '.' && is_digit(s[k + 1])) {
        frac_from = ++k;
        while (k < n && is_digit(s[k])) k++;
        frac_to = k;
    }
    if (int_to == int_from && frac_to == frac_from) return -1;
    uint64_t mantissa = 0;
    int significant = 0;
    for (int64_t i = int_from; i < frac_to; i++) {
        if (i == int_to) i = frac_from;
        if (i >= frac_to) break;
        if (significant || s[i] != '0') significant++;
        mantissa = mantissa * 10 + (uint64_t)(s[i] - '0');
        if (significant > 15) break;
    }
    int64_t fraction = frac_to - frac_from;
    if (significant <= 15 && fraction <= 22) {
        double v = (double)mantissa / POW10[fraction];
        *value = negative ? -v : v;
        return k;
    }
    char small[64];
    int64_t len = k - j;
    char *text = len < (int64_t)sizeof small ? small : malloc((size_t)len + 1);
    if (text == NULL) {
        *value = NAN;  /* cannot happen for a chunk that fits in memory twice over */
        return k;
    }
    memcpy(text, s + j, (size_t)len);
    text[len] = 0;
    *value = C_NUMERIC ? strtod_l(text, NULL, C_NUMERIC) : strtod(text, NULL);
    if (text != small) free(text);
    return k;
}

/* Every G or M command of the chunk s[0..n), one row each, as replay.Parser.parse reads
 * it: upper case; `;` to the end of the line is a comment; a word is a letter, spaces or
 * tabs, and a number; a line's command is its first word when that is G (0 to 999) or M
 * (0 and above) with a whole number, coded as the number (G) or 1000 plus it (M); the
 * other words of its line set its X Y Z E F P S (the last of a repeated word wins, NaN
 * where absent). Writes code[i], line[i] (0-based within the chunk) and words[w * cap + i];
 * returns the number of commands, at most cap (the chunk's newlines plus one). */
int64_t arxeld_commands(const uint8_t *s, int64_t n, double *code, int64_t *line, double *words, int64_t cap) {
    int64_t count = 0, ln = 0, cmd = -1;
    int first = 1;
    int64_t i = 0;
    while (i < n) {
        uint8_t c = s[i];
        if (c == '\n') {
            ln++;
            first = 1;
            cmd = -1;
            i++;
            continue;
        }
        if (c == ';') {
            while (i < n && s[i] != '\n') i++;
            continue;
        }
        if (c >= 'a' && c <= 'z') c -= 32;
        if (c < 'A' || c > 'Z') {
            i++;
            continue;
        }
        int64_t j = i + 1;
        while (j < n && (s[j] == ' ' || s[j] == '\t')) j++;
        double v;
        int64_t end = number(s, j, n, &v);
        if (end < 0) {
            i++;  /* a letter without a number is passed over, as the expression passes it */
            continue;
        }
        i = end;
        if (first) {
            first = 0;
            int whole = v == floor(v);
            double at = c == 'G' && whole && v >= 0 && v < 1000 ? v : c == 'M' && whole && v >= 0 ? 1000 + v : -1;
            if (at < 0 || count >= cap) continue;
            cmd = count++;
            code[cmd] = at;
            line[cmd] = ln;
            for (int w = 0; w < 7; w++) words[w * cap + cmd] = NAN;
        } else if (cmd >= 0) {
            const char *w = strchr(WORDS, c);  /* c is a letter, never the terminator */
            if (w != NULL) words[(w - WORDS) * cap + cmd] = v;
        }
    }
    return count;
}

/* Writing, as Python's %-format writes: "%d" and "%.Nf", correctly rounded (ties to even
 * on the exact binary value), "-" on every negative value, zero and NaN aside. */

static char *put_text(char *o, const char *t) {
    while (*t) *o++ = *t++;
    return o;
}

static char *put_int(char *o, int64_t v) {
    char digits[24];
    int k = 0;
    uint64_t u = v < 0 ? (uint64_t)0 - (uint64_t)v : (uint64_t)v;
    do {
        digits[k++] = (char)('0' + u % 10);
        u /= 10;
    } while (u);
    if (v < 0) *o++ = '-';
    while (k) *o++ = digits[--k];
    return o;
}

/* At most 3 + 309 + 1 + 5 characters: the longest "%.5f" of a double. */
#define MAX_FIXED 330

static char *put_fixed(char *o, double v, int places) {
    if (isnan(v)) return put_text(o, "nan");
    if (isinf(v)) return put_text(o, v < 0 ? "-inf" : "inf");
    double scale = POW10[places], a = fabs(v) * scale;
    /* The product is rounded once, by at most half an ulp: where it is not that close to a
     * tie, it rounds as the exact value does. Near a tie (or too large), glibc's printf,
     * which rounds the exact value, decides. */
    if (a < 4503599627370496.0) {
        double whole = floor(a), frac = a - whole;
        if (fabs(frac - 0.5) > a * 4.5e-16 + 1e-300) {
            uint64_t u = (uint64_t)whole + (frac > 0.5);
            uint64_t p = (uint64_t)scale;
            if (signbit(v)) *o++ = '-';
            o = put_int(o, (int64_t)(u / p));
            *o++ = '.';
            uint64_t f = u % p;
            for (int d = places - 1; d >= 0; d--) {
                o[d] = (char)('0' + f % 10);
                f /= 10;
            }
            return o + places;
        }
    }
    locale_t before = uselocale(C_NUMERIC);  /* (locale_t)0 leaves the locale as it is */
    int written = snprintf(o, MAX_FIXED + 1, "%.*f", places, v);
    uselocale(before);
    return o + written;
}

static char *put_e_line(char *o, double e) {  /* a retract or prime: E alone */
    o = put_text(o, "G1 E");
    o = put_fixed(o, e, 5);
    return put_text(o, " F1800\n");
}

/* The G-code lines of n moves, as toolpath.gcode_chunks writes them in numpy's absence:
 * per move, "; floor" where floor[j] is not NaN, "; arxel" where arxel[j] >= 0, the
 * retract before, the move (G0 for travel[j], else G1 with E), the dwell, the retract and
 * re-prime after, the prime. r is the retract length. Returns the bytes written, or -1
 * when cap would not hold them. */
int64_t arxeld_move_lines(int64_t n, const uint8_t *travel, const double *x, const double *y, const double *z,
                          const double *e, const int64_t *feed, const double *floor_z, const int64_t *arxel,
                          const int64_t *level, const int64_t *piece, const uint8_t *retract_before,
                          const int64_t *dwell_ms, const uint8_t *retract_after, const uint8_t *prime_after,
                          double r, char *out, int64_t cap) {
    char *o = out;
    for (int64_t j = 0; j < n; j++) {
        /* the most one move writes: 11 numbers of at most MAX_FIXED characters and the words */
        if (cap - (o - out) < 12 * MAX_FIXED + 200) return -1;
        if (!isnan(floor_z[j])) {
            o = put_text(o, "; floor ");
            o = put_fixed(o, floor_z[j], 3);
            *o++ = '\n';
        }
        if (arxel[j] >= 0) {
            o = put_text(o, "; arxel ");
            o = put_int(o, arxel[j]);
            o = put_text(o, " level ");
            o = put_int(o, level[j]);
            o = put_text(o, " piece ");
            o = put_int(o, piece[j]);
            *o++ = '\n';
        }
        if (retract_before[j]) o = put_e_line(o, e[j] - r);
        o = put_text(o, travel[j] ? "G0 X" : "G1 X");
        o = put_fixed(o, x[j], 3);
        o = put_text(o, " Y");
        o = put_fixed(o, y[j], 3);
        o = put_text(o, " Z");
        o = put_fixed(o, z[j], 3);
        if (!travel[j]) {
            o = put_text(o, " E");
            o = put_fixed(o, e[j], 5);
        }
        o = put_text(o, " F");
        o = put_int(o, feed[j]);
        *o++ = '\n';
        if (dwell_ms[j] > 0) {
            o = put_text(o, "G4 P");
            o = put_int(o, dwell_ms[j]);
            *o++ = '\n';
        }
        if (retract_after[j]) {
            o = put_e_line(o, e[j] - r);
            o = put_e_line(o, e[j]);
        }
        if (prime_after[j]) o = put_e_line(o, e[j]);
    }
    return o - out;
}

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_text", "arxeld's G-code text in C (ctypes)", -1, NULL};

PyMODINIT_FUNC PyInit__text(void) { return PyModule_Create(&module); }
