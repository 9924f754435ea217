/* The compensation chain of piezo-hil in C: the benchmark's compiled baseline (chain: the paper's; chain_full: below).
 *
 * Shaper (sparse FIR over a ring buffer) -> PI model (play operators, weighted sum) ->
 * limiter (range, then slew), in the order of operations of the numba kernels and of
 * piezo_hil.bench.kernels.python_chain. Built by `piezo-hil bench` with `cc -O2 -shared -fPIC`
 * and called through ctypes (piezo_hil.bench.kernels.c_chain).
 */
void chain(const double *x, long n, const long *delays, const double *sw, long taps,
           double *ring, long size, long *pos_arr, const double *r, const double *h, double *z,
           long nop, double vmin, double vmax, double step, double *last_arr, double *out)
{
    long pos = *pos_arr;
    double last = *last_arr;
    for (long i = 0; i < n; i++) {
        if (++pos == size) pos = 0;
        ring[pos] = x[i];
        double s = 0.0;
        for (long k = 0; k < taps; k++) {
            long j = pos - delays[k];
            if (j < 0) j += size;
            s += sw[k] * ring[j];
        }
        double y = 0.0;
        for (long k = 0; k < nop; k++) {
            double zz = z[k], lo = s - r[k], hi = s + r[k];
            if (zz < lo) zz = lo; else if (zz > hi) zz = hi;
            z[k] = zz;
            y += h[k] * zz;
        }
        double v = y;
        if (!(v >= vmin)) v = v < vmin ? vmin : last; else if (v > vmax) v = vmax;
        double d = v - last;
        if (d > step) v = last + step; else if (d < -step) v = last - step;
        out[i] = v;
        last = v;
    }
    *pos_arr = pos;
    *last_arr = last;
}

#include <math.h>

/* The full chain, in the arithmetic of piezo_hil.stages.compensator.compensator_kernel: shaper ->
 * lag model -> creep inverse -> P^-1 (analytic for a quadratic, else the table and Newton steps of
 * piezo_hil.stages.gpi.poly_pack) -> PI inverse -> lag inverse -> limiter. States are updated in
 * place: lagm = [b, 1/b, y], creep = [f (m), r (m), c (m)], laginv = [b, 1/b, w], pp as poly_pack. */
void chain_full(const double *x, long n, const long *delays, const double *sw, long taps,
                double *ring, long size, long *pos_arr, double *lagm, double *creep, long m,
                const double *pp, const double *r, const double *h, double *z, long nop,
                double *laginv, double vmin, double vmax, double step, double *last_arr, double *out)
{
    long pos = *pos_arr;
    double last = *last_arr, y = lagm[2], w = laginv[2];
    const double b = lagm[0], inv_b = laginv[1];
    const double kind = pp[0], lo = pp[1], hi = pp[2], p_lo = pp[3], p_hi = pp[4], d_lo = pp[5], d_hi = pp[6];
    const long steps = (long)pp[7], nc = (long)pp[8], top = 9 + nc - 1;
    const double a2 = nc > 2 ? pp[11] : 0.0, inv_dy = pp[9 + nc];
    const long ntab = (long)pp[9 + nc + 1];
    const double *tab = pp + 9 + nc + 2;
    for (long i = 0; i < n; i++) {
        if (++pos == size) pos = 0;
        ring[pos] = x[i];
        double s = 0.0;
        for (long k = 0; k < taps; k++) {
            long j = pos - delays[k];
            if (j < 0) j += size;
            s += sw[k] * ring[j];
        }
        /* lag model */
        double d = s - y;
        if (fabs(d) <= 1e-13 * (1.0 + fabs(s))) y = s; else y = y + b * d;
        /* creep inverse */
        double total = 0.0;
        for (long j = 0; j < m; j++) total += creep[2 * m + j];
        double sv = y - total;
        for (long j = 0; j < m; j++) {
            double c = creep[2 * m + j];
            creep[2 * m + j] = c + creep[m + j] * (creep[j] * sv - c);
        }
        /* P^-1 */
        double q;
        if (sv <= p_lo) q = lo + (sv - p_lo) / d_lo;
        else if (sv >= p_hi) q = hi + (sv - p_hi) / d_hi;
        else if (kind == 1.0) q = sv;
        else if (kind == 2.0) q = 2.0 * sv / (1.0 + sqrt(fmax(1.0 + 4.0 * a2 * sv, 0.0)));
        else {
            double t = (sv - p_lo) * inv_dy;
            long k = (long)t;
            if (k > ntab - 2) k = ntab - 2;
            double q0 = tab[k];
            q = q0 + (t - k) * (tab[k + 1] - q0);
            for (long it = 0; it < steps; it++) {
                double p = pp[top], dp = 0.0;
                for (long j = top - 1; j >= 9; j--) { dp = dp * q + p; p = p * q + pp[j]; }
                q -= (p - sv) / dp;
            }
        }
        /* PI inverse: the sum in four interleaved partial sums, the reassociation numba is allowed
         * (fastmath reassoc) and -O2 is not, so both compilers may vectorise it */
        double acc[4] = {0.0, 0.0, 0.0, 0.0};
        for (long k = 0; k < nop; k++) {
            double zz = z[k], l = q - r[k], u = q + r[k];
            zz = zz < l ? l : (zz > u ? u : zz);
            z[k] = zz;
            acc[k & 3] += h[k] * zz;
        }
        double v = (acc[0] + acc[1]) + (acc[2] + acc[3]);
        /* lag inverse */
        double cmd = w + (v - w) * inv_b;
        w = v;
        /* limiter */
        if (!(cmd >= vmin)) cmd = cmd < vmin ? vmin : last; else if (cmd > vmax) cmd = vmax;
        double dd = cmd - last;
        if (dd > step) cmd = last + step; else if (dd < -step) cmd = last - step;
        out[i] = cmd;
        last = cmd;
    }
    *pos_arr = pos;
    *last_arr = last;
    lagm[2] = y;
    laginv[2] = w;
}
