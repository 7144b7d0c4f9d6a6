/* The hot-end collision search of arxeld.geometry.nozzle (hit_pairs, move_hits and the
 * support rule of supported_starts), compiled.
 *
 * Why C: the search is a loop over nozzle positions, each meeting the few printed points
 * in its reach. numpy and a k-d tree do it in about 3 µs a position, most of it spent
 * walking the tree for positions that meet nothing; a plan of 10^5 arxels has tens of
 * millions of positions. Here each position looks up square cells of printed points,
 * sorted by height in each cell, and reads only the heights it can meet.
 *
 * The rule is nozzle.py's, evaluated with the same floating-point operations in the same
 * order (built with -ffp-contract=off, so no fused multiply-add changes a rounding):
 * tests/test_design.py checks this search against the numpy one and against the
 * independent brute force. It is loaded with ctypes; the module init below only makes
 * the file an importable extension, so that setuptools builds it and
 * importlib finds its path.
 */
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define MAX_CELLS_PER_POINT 4  /* a sparse spread of points gets coarser cells, not a larger grid */
#define MAX_STEPS 400000.0     /* nozzle.MAX_STEPS */

typedef struct {
    double tip_r;   /* tip radius + half a strand */
    double tan_theta;
    double cone_length;
    double above;   /* dz above which a strand touches the tip */
    double rho2;    /* joint radius squared */
    double reach;   /* the cone's top disc, with half a strand */
    double box[4];  /* the head's sideways bounds around the tip (x0, y0, x1, y1) */
    const double *poly;  /* head polygon, n_poly (x, y) pairs */
    int64_t n_poly;
    int64_t later_only;
} Model;

typedef struct {
    const double *pts;       /* (m, 3), sorted by cell, then by height */
    const double *time;      /* (m) */
    const int64_t *move;     /* (m) */
    const int64_t *group;    /* (m), or NULL: a tip never meets a point of its own group */
    const int64_t *start;    /* (nx * ny + 1): each cell's first point */
    const double *top;       /* (nx * ny): each cell's highest point */
    int64_t nx, ny;
    double x0, y0, cell;
} Grid;

/* hypot(x, y) < r, as numpy's np.hypot decides it, but with hypot called only where the
 * squares are too close to r² to tell (hypot is a tenth of a plan's time otherwise). */
static int within(double x, double y, double r) {
    double d2 = x * x + y * y, r2 = r * r;
    if (!(r2 > 1e-200))  /* squares that underflow tell nothing */
        return hypot(x, y) < r;
    if (d2 < r2 * (1 - 1e-12))
        return 1;
    if (d2 > r2 * (1 + 1e-12))
        return 0;
    return hypot(x, y) < r;
}

static int under_head(const Model *m, double x, double y) {
    if (within(x, y, m->reach))
        return 1;
    int cross = 0;
    for (int64_t k = 0; k < m->n_poly; k++) {
        double x0 = m->poly[2 * k], y0 = m->poly[2 * k + 1];
        int64_t n = (k + 1) % m->n_poly;
        double x1 = m->poly[2 * n], y1 = m->poly[2 * n + 1];
        if (y0 == y1)
            continue;
        int spans = (y0 > y) != (y1 > y);
        double at = x0 + (y - y0) * (x1 - x0) / (y1 - y0);
        cross ^= spans & (x < at);
    }
    return cross;
}

/* First index in [lo, hi) whose height is at least z (heights ascending). */
static int64_t first_at_least(const double *pts, int64_t lo, int64_t hi, double z) {
    while (lo < hi) {
        int64_t mid = lo + (hi - lo) / 2;
        if (pts[3 * mid + 2] < z)
            lo = mid + 1;
        else
            hi = mid;
    }
    return lo;
}

/* A cell's index along an axis of n cells, from its coordinate in cells (NaN: 0). */
static int64_t clamp(double v, int64_t n) { return !(v >= 0) ? 0 : (v >= (double)(n - 1) ? n - 1 : (int64_t)v); }

/* One nozzle position to search: where it is, its move's ends and time, the move whose
 * strand it is still attached to (NONE for none), and what to report it as. */
#define NONE INT64_MIN
typedef struct {
    const double *p, *start, *end;
    double time;
    int64_t attached, id, k, group;
} Tip;

typedef struct {
    int64_t *id, *k, *q;  /* k may be NULL */
    int64_t cap, found;
} Out;

/* The exemptions of the pair (tip, point j), once its time and outline tests passed. */
static int counts(const Model *m, const Grid *g, const Tip *t, int64_t j) {
    const double *q = g->pts + 3 * j;
    const double *ends[2] = {t->start, t->end};
    for (int e = 0; e < 2; e++) {
        double d0 = q[0] - ends[e][0], d1 = q[1] - ends[e][1], d2 = q[2] - ends[e][2];
        if (!(d0 * d0 + d1 * d1 + d2 * d2 >= m->rho2))
            return 0;
    }
    if (t->attached != NONE && t->attached == g->move[j]) {
        const double *p = t->p, *s = t->start;
        double d0 = p[0] - s[0], d1 = p[1] - s[1], d2 = p[2] - s[2];
        if (d0 * d0 + d1 * d1 + d2 * d2 < m->rho2)
            return 0;
    }
    return 1;
}

typedef struct {
    double z;
    int64_t at;
} Key;

/* Sort keys by height, stably: insertion sort for short runs, merge sort above. */
static void sort_keys(Key *a, Key *tmp, int64_t n) {
    if (n <= 24) {
        for (int64_t i = 1; i < n; i++) {
            Key k = a[i];
            int64_t j = i;
            for (; j > 0 && a[j - 1].z > k.z; j--)
                a[j] = a[j - 1];
            a[j] = k;
        }
        return;
    }
    int64_t h = n / 2;
    sort_keys(a, tmp, h);
    sort_keys(a + h, tmp, n - h);
    int64_t i = 0, j = h, o = 0;
    while (i < h && j < n)
        tmp[o++] = a[j].z < a[i].z ? a[j++] : a[i++];
    while (i < h)
        tmp[o++] = a[i++];
    while (j < n)
        tmp[o++] = a[j++];
    memcpy(a, tmp, (size_t)n * sizeof(Key));
}

/* Sort the printed points into square cells of the plane (a counting sort), and by height
 * within each cell. Returns 0, or -1 when memory ran out. */
static int build_grid(Grid *g, const double *raw, const double *raw_time, const int64_t *raw_move,
                      const int64_t *raw_group, int64_t m, double cell, int64_t **perm_out, double **pts_out,
                      double **time_out, int64_t **move_out, int64_t **group_out) {
    double x0 = raw[0], y0 = raw[1], x1 = raw[0], y1 = raw[1];
    for (int64_t j = 1; j < m; j++) {
        double x = raw[3 * j], y = raw[3 * j + 1];
        x0 = x < x0 ? x : x0, x1 = x > x1 ? x : x1;
        y0 = y < y0 ? y : y0, y1 = y > y1 ? y : y1;
    }
    double limit = (double)(m * MAX_CELLS_PER_POINT > 1024 ? m * MAX_CELLS_PER_POINT : 1024);
    double cells = (floor((x1 - x0) / cell) + 1) * (floor((y1 - y0) / cell) + 1);
    if (cells > limit)
        cell *= sqrt(cells / limit) * 1.01;
    /* A spread along one line needs more than the square root: double the cell until it fits. */
    cells = (floor((x1 - x0) / cell) + 1) * (floor((y1 - y0) / cell) + 1);
    while (isfinite(cells) && cells > limit) {
        cell *= 2;
        cells = (floor((x1 - x0) / cell) + 1) * (floor((y1 - y0) / cell) + 1);
    }
    int64_t nx = 1, ny = 1;  /* one cell for a spread that is not finite (each search then meets every point) */
    if (isfinite(cells))
        nx = (int64_t)floor((x1 - x0) / cell) + 1, ny = (int64_t)floor((y1 - y0) / cell) + 1;
    int64_t nc = nx * ny;
    int64_t *start = calloc((size_t)nc + 1, sizeof(int64_t));
    double *top = malloc((size_t)nc * sizeof(double));
    int64_t *key = malloc((size_t)m * sizeof(int64_t));
    Key *keys = malloc((size_t)m * sizeof(Key)), *tmp = malloc((size_t)m * sizeof(Key));
    int64_t *perm = malloc((size_t)m * sizeof(int64_t)), *move = malloc((size_t)m * sizeof(int64_t));
    int64_t *fill = malloc((size_t)nc * sizeof(int64_t));  /* each cell's next free slot */
    double *pts = malloc((size_t)m * 3 * sizeof(double)), *time = malloc((size_t)m * sizeof(double));
    int64_t *group = raw_group ? malloc((size_t)m * sizeof(int64_t)) : NULL;
    if (!start || !top || !key || !keys || !tmp || !perm || !move || !fill || !pts || !time || (raw_group && !group)) {
        free(start), free(top), free(key), free(keys), free(tmp), free(perm), free(move), free(fill), free(pts);
        free(time), free(group);
        return -1;
    }
    for (int64_t j = 0; j < m; j++) {
        key[j] = clamp(floor((raw[3 * j] - x0) / cell), nx) * ny + clamp(floor((raw[3 * j + 1] - y0) / cell), ny);
        start[key[j] + 1]++;
    }
    for (int64_t c = 0; c < nc; c++)
        start[c + 1] += start[c];
    memcpy(fill, start, (size_t)nc * sizeof(int64_t));
    for (int64_t j = 0; j < m; j++) {
        int64_t o = fill[key[j]]++;
        keys[o].z = raw[3 * j + 2], keys[o].at = j;
    }
    for (int64_t c = 0; c < nc; c++) {
        int64_t lo = start[c], hi = start[c + 1];
        sort_keys(keys + lo, tmp, hi - lo);
        top[c] = hi > lo ? keys[hi - 1].z : -INFINITY;
    }
    for (int64_t o = 0; o < m; o++) {
        int64_t j = keys[o].at;
        perm[o] = j, move[o] = raw_move[j], time[o] = raw_time[j];
        if (group)
            group[o] = raw_group[j];
        memcpy(pts + 3 * o, raw + 3 * j, 3 * sizeof(double));
    }
    free(key), free(keys), free(tmp), free(fill);
    g->pts = pts, g->time = time, g->move = move, g->group = group, g->start = start, g->top = top;
    g->nx = nx, g->ny = ny, g->x0 = x0, g->y0 = y0, g->cell = cell;
    *perm_out = perm, *pts_out = pts, *time_out = time, *move_out = move, *group_out = group;
    return 0;
}

typedef struct {
    Model model;
    Grid grid;
    int64_t *perm, *move, *group;
    double *pts, *time;
    double *reach_top[2];  /* window_top for the cone's box and for the head's */
} Search;

/* Every printed point the hot end at one position hits, added to `out`. */
static void search_tip(const Search *s, const Tip *t, Out *out) {
    const Model *mo = &s->model;
    const Grid *g = &s->grid;
    const int64_t *perm = s->perm;
    const double slack = 1e-6;  /* mm: the cells and height windows are searched this much wider */
    const double *p = t->p;
    double cone_r = mo->reach;  /* the cone's top, with half a strand: as wide as it gets */
    int64_t at = clamp(floor((p[0] - g->x0) / g->cell), g->nx) * g->ny + clamp(floor((p[1] - g->y0) / g->cell), g->ny);
    for (int part = 0; part < 2; part++) {  /* the cone, then the head */
        double bx0 = part ? mo->box[0] : -cone_r, by0 = part ? mo->box[1] : -cone_r;
        double bx1 = part ? mo->box[2] : cone_r, by1 = part ? mo->box[3] : cone_r;
        double z_lo = p[2] + (part ? mo->cone_length : mo->above) - slack;
        double z_hi = p[2] + mo->cone_length + slack;
        if (s->reach_top[part][at] < z_lo)
            continue;
        int64_t cx0 = clamp(floor((p[0] + bx0 - slack - g->x0) / g->cell), g->nx);
        int64_t cx1 = clamp(floor((p[0] + bx1 + slack - g->x0) / g->cell), g->nx);
        int64_t cy0 = clamp(floor((p[1] + by0 - slack - g->y0) / g->cell), g->ny);
        int64_t cy1 = clamp(floor((p[1] + by1 + slack - g->y0) / g->cell), g->ny);
        for (int64_t cx = cx0; cx <= cx1; cx++) {
            for (int64_t cy = cy0; cy <= cy1; cy++) {
                int64_t c = cx * g->ny + cy;
                int64_t lo = g->start[c], hi = g->start[c + 1];
                if (lo == hi || g->top[c] < z_lo)
                    continue;
                for (int64_t j = first_at_least(g->pts, lo, hi, z_lo); j < hi; j++) {
                    const double *q = g->pts + 3 * j;
                    if (!part && q[2] > z_hi)
                        break;
                    if (mo->later_only && !(g->time[j] < t->time))
                        continue;  /* printed later: first, as it is the cheapest test */
                    if (g->group && g->group[j] == t->group)
                        continue;
                    double dz = q[2] - p[2];
                    double dx = q[0] - p[0], dy = q[1] - p[1];
                    int hit = part ? (dz > mo->cone_length && under_head(mo, dx, dy))
                                   : (dz > mo->above && dz <= mo->cone_length
                                      && within(dx, dy, mo->tip_r + (dz > 0.0 ? dz : 0.0) * mo->tan_theta));
                    if (hit && counts(mo, g, t, j)) {
                        if (out->found < out->cap) {
                            out->id[out->found] = t->id, out->q[out->found] = perm[j];
                            if (out->k)
                                out->k[out->found] = t->k;
                        }
                        out->found++;
                    }
                }
            }
        }
    }
}

/* A window's offset in cells, held within the grid's size (a wider window sees no more). */
static int64_t offset(double o, int64_t n) { return !(o > -(double)n) ? -n : (o > (double)n ? n : (int64_t)o); }

/* Per cell, the highest point in any cell that a position in it may search with the box
 * x0 .. x1, y0 .. y1 around it (mm): a position whose part of the hot end cannot reach that
 * high skips the part with one look instead of one per cell. NULL when memory ran out. */
static double *window_top(const Grid *g, double x0, double y0, double x1, double y1) {
    /* A search from cell c meets cells c + floor(x0 / cell) - 1 .. c + floor(x1 / cell) + 1, and
     * one more each side for the slack and the rounding of the box's ends. */
    int64_t nx = g->nx, ny = g->ny;
    int64_t ox0 = offset(floor(x0 / g->cell) - 2, nx), ox1 = offset(floor(x1 / g->cell) + 2, nx);
    int64_t oy0 = offset(floor(y0 / g->cell) - 2, ny), oy1 = offset(floor(y1 / g->cell) + 2, ny);
    double *along_y = malloc((size_t)(nx * ny) * sizeof(double)), *out = malloc((size_t)(nx * ny) * sizeof(double));
    if (!along_y || !out) {
        free(along_y), free(out);
        return NULL;
    }
    for (int64_t cx = 0; cx < nx; cx++)
        for (int64_t cy = 0; cy < ny; cy++) {
            double top = -INFINITY;
            for (int64_t y = cy + oy0 < 0 ? 0 : cy + oy0; y <= cy + oy1 && y < ny; y++)
                top = g->top[cx * ny + y] > top ? g->top[cx * ny + y] : top;
            along_y[cx * ny + cy] = top;
        }
    for (int64_t cx = 0; cx < nx; cx++)
        for (int64_t cy = 0; cy < ny; cy++) {
            double top = -INFINITY;
            for (int64_t x = cx + ox0 < 0 ? 0 : cx + ox0; x <= cx + ox1 && x < nx; x++)
                top = along_y[x * ny + cy] > top ? along_y[x * ny + cy] : top;
            out[cx * ny + cy] = top;
        }
    free(along_y);
    return out;
}

static void close_search(Search *s) {
    free(s->perm), free(s->pts), free(s->time), free(s->move), free(s->group), free((void *)s->grid.start);
    free((void *)s->grid.top);
    free(s->reach_top[0]), free(s->reach_top[1]);
}

static int open_search(Search *s, const double *model_d, const double *poly, int64_t n_poly, int64_t later_only,
                       const double *raw, const double *raw_time, const int64_t *raw_move, const int64_t *raw_group,
                       int64_t m) {
    Model md = {model_d[0], model_d[1], model_d[2], model_d[3], model_d[4], model_d[5],
                {model_d[6], model_d[7], model_d[8], model_d[9]}, poly, n_poly, later_only};
    s->model = md;
    s->reach_top[0] = s->reach_top[1] = NULL;
    if (build_grid(&s->grid, raw, raw_time, raw_move, raw_group, m, model_d[10], &s->perm, &s->pts, &s->time,
                   &s->move, &s->group))
        return -1;
    double r = md.reach;
    s->reach_top[0] = window_top(&s->grid, -r, -r, r, r);
    s->reach_top[1] = window_top(&s->grid, md.box[0], md.box[1], md.box[2], md.box[3]);
    if (!s->reach_top[0] || !s->reach_top[1]) {
        close_search(s);
        return -1;
    }
    return 0;
}

/* All (tip, point) pairs where the hot end at a given tip hits a point: returns how many
 * there are and writes the first `cap` of them to out_t, out_q (indices into the arrays
 * given), or -1 when memory ran out. `attached` may be NULL. */
int64_t arxeld_hit_pairs(const double *model_d, const double *poly, int64_t n_poly, int64_t later_only,
                         const double *tip, const double *t_start, const double *t_end, const double *t_time,
                         const int64_t *attached, int64_t n_tip,
                         const double *raw, const double *raw_time, const int64_t *raw_move, int64_t m,
                         int64_t *out_t, int64_t *out_q, int64_t cap) {
    if (n_tip == 0 || m == 0)
        return 0;
    Search s;
    if (open_search(&s, model_d, poly, n_poly, later_only, raw, raw_time, raw_move, NULL, m))
        return -1;
    Out out = {out_t, NULL, out_q, cap, 0};
    for (int64_t i = 0; i < n_tip; i++) {
        Tip t = {tip + 3 * i, t_start + 3 * i, t_end + 3 * i, t_time[i], attached ? attached[i] : NONE, i, 0, 0};
        search_tip(&s, &t, &out);
    }
    close_search(&s);
    return out.found;
}

/* The same search for whole moves, sampled here as nozzle.sample_moves samples them (every
 * `step` mm or less, both ends included) and thinned as nozzle._lowest_on_verticals thins
 * them: of a vertical move, only the lowest position within ρ of its start and the lowest
 * beyond. Writes (move, sample, point) triples; `attached` may be NULL, and so may `m_group` and
 * `raw_group` (both or neither): a move never meets a point of its own group. Named anew when the
 * groups came in: a build from before them lacks this name and is refused, not called wrongly. */
int64_t arxeld_move_hits_grouped(const double *model_d, const double *poly, int64_t n_poly, int64_t later_only,
                         const double *m_start, const double *m_end, const double *m_time, const int64_t *attached,
                         const int64_t *m_group, int64_t n_move, double step,
                         const double *raw, const double *raw_time, const int64_t *raw_move,
                         const int64_t *raw_group, int64_t m,
                         int64_t *out_s, int64_t *out_k, int64_t *out_q, int64_t cap) {
    if (n_move == 0 || m == 0)
        return 0;
    Search s;
    if (open_search(&s, model_d, poly, n_poly, later_only, raw, raw_time, raw_move, m_group ? raw_group : NULL, m))
        return -1;
    Out out = {out_s, out_k, out_q, cap, 0};
    for (int64_t i = 0; i < n_move; i++) {
        const double *a = m_start + 3 * i, *b = m_end + 3 * i;
        double d[3] = {b[0] - a[0], b[1] - a[1], b[2] - a[2]};
        double length = sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
        double steps = ceil(length / step - 1e-9);
        if (steps > MAX_STEPS)
            steps = MAX_STEPS;  /* nozzle.MAX_STEPS: a far position is already a finding */
        int64_t count = (steps > 1.0 ? (int64_t)steps : 1) + 1;
        int vertical = hypot(d[0], d[1]) < 1e-9;
        double p[3], low[2][3];
        int64_t low_k[2] = {-1, -1};
        int64_t group = m_group ? m_group[i] : 0;
        Tip t = {p, a, b, m_time[i], attached ? attached[i] : NONE, i, 0, group};
        for (int64_t k = 0; k < count; k++) {
            double f = (double)k / (double)(count - 1);
            for (int c = 0; c < 3; c++)
                p[c] = a[c] + f * d[c];
            if (!vertical) {
                t.k = k;
                search_tip(&s, &t, &out);
                continue;
            }
            double e0 = p[0] - a[0], e1 = p[1] - a[1], e2 = p[2] - a[2];
            int near = e0 * e0 + e1 * e1 + e2 * e2 < s.model.rho2;
            if (low_k[near] < 0 || p[2] < low[near][2])
                low_k[near] = k, memcpy(low[near], p, sizeof p);
        }
        for (int g = 0; g < 2 && vertical; g++) {
            if (low_k[g] >= 0) {
                Tip lowest = {low[g], a, b, m_time[i], attached ? attached[i] : NONE, i, low_k[g], group};
                search_tip(&s, &lowest, &out);
            }
        }
    }
    close_search(&s);
    return out.found;
}

/* Which starts have a point of an earlier time within `radius` (distance at most radius):
 * writes 1 or 0 to out[k] per start; returns 0, or -1 when memory ran out. Only the points
 * in the starts' box, grown by the radius, are sorted into cells. */
int64_t arxeld_supported(const double *starts, const double *s_time, int64_t n_start, const double *raw,
                         const double *raw_time, int64_t m, double radius, uint8_t *out) {
    memset(out, 0, (size_t)n_start);
    if (n_start == 0 || m == 0)
        return 0;
    double lo[3], hi[3];
    for (int a = 0; a < 3; a++)
        lo[a] = hi[a] = starts[a];
    for (int64_t k = 1; k < n_start; k++)
        for (int a = 0; a < 3; a++)
            lo[a] = fmin(lo[a], starts[3 * k + a]), hi[a] = fmax(hi[a], starts[3 * k + a]);
    double *near = malloc((size_t)m * 3 * sizeof(double)), *near_time = malloc((size_t)m * sizeof(double));
    int64_t *near_move = calloc((size_t)m, sizeof(int64_t));
    if (!near || !near_time || !near_move) {
        free(near), free(near_time), free(near_move);
        return -1;
    }
    int64_t n = 0;
    for (int64_t j = 0; j < m; j++) {
        const double *q = raw + 3 * j;
        double r = radius + 1e-6;
        if (q[0] >= lo[0] - r && q[0] <= hi[0] + r && q[1] >= lo[1] - r && q[1] <= hi[1] + r && q[2] >= lo[2] - r
            && q[2] <= hi[2] + r) {
            memcpy(near + 3 * n, q, 3 * sizeof(double));
            near_time[n++] = raw_time[j];
        }
    }
    Grid g;
    int64_t *perm, *move, *group;
    double *pts, *time;
    int failed = n > 0 && build_grid(&g, near, near_time, near_move, NULL, n, radius > 0.05 ? radius : 0.05, &perm,
                                     &pts, &time, &move, &group);
    free(near), free(near_time), free(near_move);
    if (failed)
        return -1;
    if (n == 0)
        return 0;
    double r2 = radius * radius;
    for (int64_t k = 0; k < n_start; k++) {
        const double *s = starts + 3 * k;
        double r = radius + 1e-6;  /* mm: cells searched a little wider */
        int64_t cx0 = clamp(floor((s[0] - r - g.x0) / g.cell), g.nx), cx1 = clamp(floor((s[0] + r - g.x0) / g.cell), g.nx);
        int64_t cy0 = clamp(floor((s[1] - r - g.y0) / g.cell), g.ny), cy1 = clamp(floor((s[1] + r - g.y0) / g.cell), g.ny);
        for (int64_t cx = cx0; cx <= cx1 && !out[k]; cx++) {
            for (int64_t cy = cy0; cy <= cy1 && !out[k]; cy++) {
                int64_t c = cx * g.ny + cy;
                int64_t hi_c = g.start[c + 1];
                for (int64_t j = first_at_least(g.pts, g.start[c], hi_c, s[2] - r); j < hi_c; j++) {
                    const double *q = g.pts + 3 * j;
                    if (q[2] > s[2] + r)
                        break;
                    double d0 = q[0] - s[0], d1 = q[1] - s[1], d2 = q[2] - s[2];
                    if (d0 * d0 + d1 * d1 + d2 * d2 <= r2 && g.time[j] < s_time[k]) {
                        out[k] = 1;
                        break;
                    }
                }
            }
        }
    }
    free(perm), free(pts), free(time), free(move), free((void *)g.start), free((void *)g.top);
    return 0;
}

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_hits",
                                    "arxeld's compiled collision search, loaded with ctypes", -1, NULL};

PyMODINIT_FUNC PyInit__hits(void) { return PyModule_Create(&module); }
