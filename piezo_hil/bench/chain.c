/* The compensation chain of piezo-hil in C: the benchmark's compiled baseline.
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
