/*
 * rt._kernel: the Pipeline's per-sample step (HFLTM gPC-EKF -> normal-force mapping ->
 * stability monitor) compiled, for the real-time loop and `rt analyze` alike.
 *
 * This is a transcription of rt/estimation/gpc_ekf.py (RegressionGpcEkf._step and its
 * periodic refreshes, with the HFLTM evaluator of rt/estimation/models.py),
 * rt/stability/mapping.py (NormalForceMapping.map/band) and rt/stability/warnings.py
 * (StabilityMonitor.step), wired as rt/pipeline.py wires them.  Those Python modules
 * stay the reference: tests/test_kernel.py runs both on the same drives and compares
 * step by step.  Every phase, guard, reset and counter of the Python code is here, in
 * the same order; only the arithmetic is plain loops instead of BLAS/LAPACK calls on
 * these tiny matrices (n = 9 parameters, m = 4 outputs, 20 collocation points), so the
 * two agree to rounding, not bit for bit.
 *
 * State lives in numpy arrays that the Python objects own and read (the estimator's
 * coefficients, means, spreads, flags; the mapped and filtered forces); scalars are
 * reported through one float64 array (`sc`, layout in rt/kernel.py).  The kernel never
 * raises during a step and allocates nothing after construction.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>
#include <stdlib.h>

#define MAXBUF 48

/* the scalar report (SC_*), the record row (REC_*), the step flags (F_*), the levels (LV_*),
   the HFLTM row structure, the shared constants and the refresh phases: generated from
   rt/layout.py out of the Python definitions (rt/_layout.h) */
#include "_layout.h"

typedef struct {
    PyObject_HEAD
    Py_buffer bufs[MAXBUF];
    int nbufs;
    /* dimensions and switches */
    int n, m, S, N, sqrt_mode, add_on, vif_on, decim, every;
    /* estimator constants */
    double nis_gate, lam_x;
    int conv_rows;                      /* rows of the convergence window (GpcEkf._hist) */
    const double *prior, *A, *Ap, *add, *add_coef, *scale, *R, *sqrtR, *mode, *rwq, *lower, *upper;
    int mode_on;                        /* R = diag(R) + mode mode^T (GpcEkfConfig.meas_mode) */
    double accel_sigma;                 /* GpcEkfConfig.accel_noise_mps2: R += s^2 G G^T (0: none) */
    double sG[4][4];                    /* s az_gain at the mean before this step's update */
    const double *rms_min2, *ivif_min, *in_vif, *conv_drift, *conv_std;
    /* estimator state shared with Python */
    double *coef, *u, *z, *std, *pred, *nu, *J, *hist;
    unsigned char *converged, *excited;
    /* estimator state of the kernel */
    long long k_est;
    double jw;
    int gates_open, bound_flag;
    double *gate;                       /* n */
    long long steps, skipped, resets, outliers;
    double nis;
    int flags;
    /* scratch */
    double *P, *Y, *Yc, *Ptail, *Ytail, *Cpy, *K, *Sf, *w, *dhi, *Pc, *Lc, *jac, *tmp, *Jn, *Linv;
    /* pipeline */
    double L, B, std_limit, dt_nom;
    long long k_pipe;
    int latched;
    long long resets_seen;
    double ms, a_m, l_m, sig_m, sig_a, sig_l;
    int valid;
    double *static_N;                   /* shared (4) */
    int have_P;
    double *Pm, *Pa, *Pl, *F3;         /* N, N, N, N*4 */
    /* mapping */
    double mc[4][NF];
    double mc_prior[4][NF];             /* MappingConfig.prior_coef: the description's, beyond ay_range */
    double ay_range;                    /* MappingConfig.ay_range_mps2: the calibration's lateral range, 0 = none */
    double fgain[4];                    /* MappingConfig.friction_gain: share of the estimated f_c s_c */
    double h_s, unsprung[4];
    double bar[4];                      /* anti-roll-bar rate per corner (mapping.bar_rates), N/m */
    int bar_on;
    double zoff[4];                     /* the bars' force on the body, unseen by the struts (z_unseen) */
    double lever[6];                    /* ImuLever.as_array: on, x, y, z, front and rear accelerometer spacing */
    double wus[4][2];                   /* NormalForceMapping.unsprung_at_strut: (own, partner) weights */
    double fsg[2];                      /* the friction sign's gains, compression and rebound (friction_sign_gains) */
    double tyre_roll_gain;              /* NormalForceMapping.tyre_roll_gain: 1 / (2 B k_t), 0 = no tyre roll */
    double acc_cg[2];                   /* the last step's ax, ay at the CG (NormalForceMapping.acc_cg) */
    double *force, *band_std;           /* shared (4) */
    int have_prev;
    double prev_d[4], vel[4];
    double vel_bias[4];                 /* the strut-velocity filter's relative-acceleration bias */
    double prev_r, racc;                /* prev_r NaN: no yaw rate seen yet */
    /* monitor */
    double caution_ltr, warning_ltr, critical_ltr, caution_ttl, warning_ttl, critical_load_frac,
        critical_ttl, ltr_context, traction_load_frac, ttl_load_frac, ltr_hyst, hold_s, enter_s,
        force_hz, rate_hz, cg_h, ttl_tau, tyre_mu;
    int ttl_model;                      /* 0 trend, 1 linear (rt.stability.warnings.TTL_MODELS) */
    double ayf, prev_ay, day, gain;     /* trend predictor state */
    double *ttl, *sforce;               /* shared (4) */
    unsigned char *traction;            /* shared (4) */
    int m_init;
    double fl[4], prevl[4], dfl[4];
    int level;
    double since, above_t[4], traction_t[4], dt_cached, a_f, a_d;
    double ltr, ltr_f, ltr_r, ssf, thr, thr_low, margin, min_frac;
    long long mon_nonfinite;            /* monitor steps refused (StabilityResult.nonfinite) */
    long long map_nonfinite;            /* mapping filters started again (MappingResult.nonfinite) */
    long long *entries;                 /* shared (8) */
    double *sc;                         /* shared (SC_N) */
} Kernel;

/* ------------------------------------------------------------------ spec parsing */
/* keys read from the spec so far (Kernel_init, under the GIL): a key Python gives that the C
   step never reads is an error, not a setting silently ignored */
static Py_ssize_t spec_reads;

static int spec_buf(Kernel *k, PyObject *spec, const char *name, Py_ssize_t n_items, int itemsize,
                    int writable, void **out)
{
    PyObject *o = PyDict_GetItemString(spec, name);
    if (o == NULL) {
        PyErr_Format(PyExc_KeyError, "kernel spec: missing %s", name);
        return -1;
    }
    if (k->nbufs >= MAXBUF) {
        PyErr_SetString(PyExc_RuntimeError, "kernel spec: too many buffers");
        return -1;
    }
    Py_buffer *v = &k->bufs[k->nbufs];
    int fl = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(o, v, fl) < 0)
        return -1;
    k->nbufs++;
    if (v->itemsize != itemsize || v->len != n_items * itemsize) {
        PyErr_Format(PyExc_ValueError, "kernel spec: %s has %zd bytes of itemsize %zd, expected %zd items of %d",
                     name, v->len, v->itemsize, n_items, itemsize);
        return -1;
    }
    if (itemsize == 8 && !(v->format && (strcmp(v->format, "d") == 0 || strcmp(v->format, "<d") == 0 ||
                                         strcmp(v->format, "q") == 0 || strcmp(v->format, "l") == 0 ||
                                         strcmp(v->format, "<q") == 0 || strcmp(v->format, "<l") == 0))) {
        PyErr_Format(PyExc_ValueError, "kernel spec: %s has format %s", name, v->format ? v->format : "?");
        return -1;
    }
    *out = v->buf;
    spec_reads++;
    return 0;
}

static int spec_f(PyObject *spec, const char *name, double *out)
{
    PyObject *o = PyDict_GetItemString(spec, name);
    if (o == NULL) {
        PyErr_Format(PyExc_KeyError, "kernel spec: missing %s", name);
        return -1;
    }
    *out = PyFloat_AsDouble(o);
    if (*out == -1.0 && PyErr_Occurred())
        return -1;
    spec_reads++;
    return 0;
}

static int spec_i(PyObject *spec, const char *name, int *out)
{
    PyObject *o = PyDict_GetItemString(spec, name);
    if (o == NULL) {
        PyErr_Format(PyExc_KeyError, "kernel spec: missing %s", name);
        return -1;
    }
    long v = PyLong_AsLong(o);
    if (v == -1 && PyErr_Occurred())
        return -1;
    *out = (int)v;
    spec_reads++;
    return 0;
}

/* ------------------------------------------------------------------ small linear algebra */
/* Lower Cholesky of the symmetric n x n a (row-major, only the lower triangle read) into l.
 * Returns 0, or the 1-based column whose pivot is not positive (LAPACK dpotrf's info). */
static int chol(const double *a, double *l, int n)
{
    for (int j = 0; j < n; j++) {
        double s = a[j * n + j];
        for (int p = 0; p < j; p++)
            s -= l[j * n + p] * l[j * n + p];
        if (!(s > 0.0))
            return j + 1;
        double d = sqrt(s);
        l[j * n + j] = d;
        for (int i = j + 1; i < n; i++) {
            double t = a[i * n + j];
            for (int p = 0; p < j; p++)
                t -= l[i * n + p] * l[j * n + p];
            l[i * n + j] = t / d;
        }
        for (int i = 0; i < j; i++)
            l[i * n + j] = 0.0;
    }
    return 0;
}

/* ------------------------------------------------------------------ HFLTM, one sample row */
/* the per-step coefficients of the model's rows: own mass, roll and pitch transfer, (with
   body inertia, n >= N_PARAMS_INERTIA) the regressors of the roll and pitch inertia terms, and
   (with strut friction, n >= N_PARAMS_FRICTION) the friction's smooth sign, u[6..9], and (with the
   speed's pitch load transfer, n = N_PARAMS_AERO) its regressor sign_c v|v|/2 from u[10] */
typedef struct {
    double own[4], roll[4], pitch[4], qroll[4], qpitch[4], fsign[4], aero[4];
    int inertia, friction, aero_on;
} Rows;

static inline void hfltm_row(const double *p, const Rows *rc, double *y)
{
    for (int c = 0; c < 4; c++) {
        double axle = p[ROW_AXLE[c][0]] + p[ROW_AXLE[c][1]];
        double side = p[ROW_SIDE[c][0]] + p[ROW_SIDE[c][1]];
        y[c] = rc->own[c] * p[c] + rc->roll[c] * (axle * p[ROW_HR[c]]) + rc->pitch[c] * (side * p[ROW_HP[c]]);
        if (rc->inertia)
            y[c] += rc->qroll[c] * p[ROW_Q[c][0]] + rc->qpitch[c] * p[ROW_Q[c][2]];
        if (rc->friction)
            y[c] -= rc->fsign[c] * p[ROW_F[c]];
        if (rc->aero_on)
            y[c] += rc->aero[c] * p[ROW_AERO];
    }
}

/* s dF_c/daz_j at the parameters p (Hfltm.az_gain, HfltmInertia.az_gain): a corner's own mass, a
   quarter of its roll and pitch terms from every accelerometer (zdd), the inertia terms */
static void az_gain(Kernel *k, const double *p)
{
    const double Ay = k->u[5] / G_MPS2, Ax = k->u[4] / G_MPS2, s = k->accel_sigma;
    double G[4][4];
    for (int c = 0; c < 4; c++) {
        double kk = 0.25 * (ROW_SR[c] * (p[ROW_AXLE[c][0]] + p[ROW_AXLE[c][1]]) / k->B * Ay * p[ROW_HR[c]]
                            + ROW_SP[c] * (p[ROW_SIDE[c][0]] + p[ROW_SIDE[c][1]]) / k->L * Ax * p[ROW_HP[c]]);
        G[c][0] = G[c][1] = G[c][2] = G[c][3] = kk;
        G[c][c] += p[c];
    }
    if (k->n >= N_PARAMS_INERTIA)
        for (int c = 0; c < 4; c++) {
            const int qr = ROW_Q[c][0], partner = ROW_Q[c][1], qp = ROW_Q[c][2], side = ROW_Q[c][3];
            G[c][c] += 0.5 * (p[qr] + p[qp]);
            G[c][partner] -= 0.5 * p[qr];
            G[c][side] -= 0.5 * p[qp];
        }
    for (int c = 0; c < 4; c++)
        for (int j = 0; j < 4; j++)
            k->sG[c][j] = G[c][j] * s;
}

static void hfltm_coefs(const Kernel *k, Rows *rc)
{
    const double *u = k->u;
    double zdd = 0.25 * u[0] + 0.25 * u[1] + 0.25 * u[2] + 0.25 * u[3];     /* [117] */
    rc->inertia = k->n >= N_PARAMS_INERTIA;
    rc->friction = k->n >= N_PARAMS_FRICTION;
    rc->aero_on = k->n == N_PARAMS_AERO;
    double v2 = rc->aero_on ? 0.5 * u[10] * fabs(u[10]) : 0.0;
    for (int c = 0; c < 4; c++) {
        rc->own[c] = u[c];
        rc->roll[c] = ROW_SR[c] / (k->B * G_MPS2) * u[5] * zdd;              /* sign zdd Ay / B */
        rc->pitch[c] = ROW_SP[c] / (k->L * G_MPS2) * u[4] * zdd;             /* sign zdd Ax / L */
        rc->qroll[c] = 0.5 * (u[c] - u[ROW_Q[c][1]]);                        /* (az_c - az_partner) / 2 */
        rc->qpitch[c] = 0.5 * (u[c] - u[ROW_Q[c][3]]);                       /* (az_c - az_side) / 2 */
        rc->fsign[c] = rc->friction ? u[6 + c] : 0.0;
        rc->aero[c] = AERO_SIGN[c] * v2;
    }
}

/* ------------------------------------------------------------------ estimator */
static void est_reset(Kernel *k)
{
    int n = k->n, S = k->S;
    memcpy(k->coef, k->prior, sizeof(double) * S * n);
    for (int i = 0; i < n * n; i++)
        k->J[i] = 0.0;
    k->jw = 0.0;
    for (int d = 0; d < n; d++) {
        k->gate[d] = 0.0;
        k->excited[d] = 0;
        k->converged[d] = 0;
        double v = 0.0;
        for (int r = 1; r < S; r++)
            v += k->coef[r * n + d] * k->coef[r * n + d];
        k->std[d] = sqrt(v);
    }
    for (int i = 0; i < k->conv_rows * n; i++)
        k->hist[i] = NAN;               /* the convergence window starts again */
    k->gates_open = 0;
}

static void est_reset_for(Kernel *k, int flag)
{
    est_reset(k);
    k->resets++;
    k->flags = flag;
}

static void est_refresh_excitation(Kernel *k)
{
    int n = k->n;
    const double *J = k->J;
    double *t = k->tmp;
    for (int d = 0; d < n; d++)             /* an infinite threshold: never (inf * jw is inf or NaN) */
        k->excited[d] = J[d * n + d] >= k->rms_min2[d] * k->jw;
    if (k->vif_on) {
        /* confounding: 1/VIF_d = 1 / (Jn^-1)_dd, Jn = D^-1/2 J D^-1/2 (+ ridge) */
        for (int d = 0; d < n; d++)
            t[d] = 1.0 / (sqrt(J[d * n + d]) + 1e-300);
        for (int a = 0; a < n; a++)
            for (int b = 0; b < n; b++)
                k->Jn[a * n + b] = a == b ? t[a] * J[a * n + b] * t[b] + 1e-6
                                          : t[a] * J[a * n + b] * t[b] * (k->in_vif[a] * k->in_vif[b]);
        if (chol(k->Jn, k->Lc, n) == 0) {
            /* Linv = L^-1 (lower), then diag(Jn^-1)_i = sum_k Linv[k][i]^2 */
            double *Li = k->Linv, *Lc = k->Lc;
            for (int j = 0; j < n; j++) {
                for (int i = 0; i < n; i++) {
                    if (i < j) {
                        Li[i * n + j] = 0.0;
                        continue;
                    }
                    double s = (i == j) ? 1.0 : 0.0;
                    for (int p = j; p < i; p++)
                        s -= Lc[i * n + p] * Li[p * n + j];
                    Li[i * n + j] = s / Lc[i * n + i];
                }
            }
            for (int i = 0; i < n; i++) {
                double s = 0.0;
                for (int q = i; q < n; q++)
                    s += Li[q * n + i] * Li[q * n + i];
                double ivif = 1.0 / s;
                k->excited[i] = k->excited[i] && (ivif >= k->ivif_min[i]);
            }
        } else {
            for (int d = 0; d < n; d++)
                k->excited[d] = 0;
        }
    }
    int all = 1;
    for (int d = 0; d < n; d++) {
        k->gate[d] = k->excited[d] ? 1.0 : 0.0;
        all = all && k->excited[d];
    }
    k->gates_open = all;
}

static void est_refresh_convergence(Kernel *k)
{
    int n = k->n, hit = 0;
    /* GpcEkf._refresh_convergence: the mean within conv_drift of its value now over the whole
       window (a NaN row, not yet seen, fails the comparison) and the spread small */
    double *row = k->hist + ((k->k_est / k->every) % k->conv_rows) * n;
    for (int d = 0; d < n; d++)
        row[d] = k->coef[d];
    for (int d = 0; d < n; d++) {
        double mean = k->coef[d];
        int settled = 1;
        for (int j = 0; j < k->conv_rows; j++)
            if (!(fabs(k->hist[j * n + d] - mean) <= k->conv_drift[d]))
                settled = 0;
        k->converged[d] = settled && (k->std[d] <= k->conv_std[d]);
        if (mean <= k->lower[d] || mean >= k->upper[d])
            hit = 1;
    }
    k->bound_flag = hit ? F_BOUND_HIT : 0;
}

/* rare path of a failed gain solve: bad state -> reset, bad input -> skip */
static void est_bad_step(Kernel *k, int info)
{
    int n = k->n, m = k->m, S = k->S;
    /* element by element (GpcEkf._bad_step): a sum of large finite values overflows
       differently in another order, and both steps must decide alike */
    int fin = 1;
    for (int i = 0; i < S * n; i++)
        fin = fin && isfinite(k->coef[i]);
    if (!fin) {
        est_reset_for(k, F_RESET_NONFINITE);
        return;
    }
    int in_ok = 1;
    for (int j = 0; j < m; j++)
        in_ok = in_ok && isfinite(k->nu[j]);
    for (int i = 0; i < S * m; i++)
        in_ok = in_ok && isfinite(k->Yc[i]);
    if (!in_ok) {
        k->skipped++;
        k->flags = F_SKIPPED;
    } else {
        /* decided on the matrix, not on the solver's return code (GpcEkf._bad_step) */
        int sf_ok = 1;
        for (int i = 0; i < m * m; i++)
            sf_ok = sf_ok && isfinite(k->Sf[i]);
        (void)info;
        est_reset_for(k, sf_ok ? F_RESET_NOT_PD : F_RESET_NONFINITE);
    }
}

static void est_step(Kernel *k, int frozen)
{
    /* m is the model's four strut forces (Kernel_init refuses any other): a constant here, so
       that the compiler unrolls the loops over the outputs */
    enum { m = 4 };
    const int n = k->n, S = k->S, N = k->N, H = S - 1;
    double *coef = k->coef, *mean = k->coef, *hi = k->coef + n;
    k->k_est++;
    int sample = (k->k_est % k->decim) == 0;
    Rows rc;
    hfltm_coefs(k, &rc);
    /* 1.-2. samples P = A coef (+ improvement 2) and outputs Y = G(u; P) */
    /* in sqrt mode the factor rows are triangular (coef row r is 0 in columns d < r - 1: the
       prior's diagonal, then chol's transpose), so the sum stops at row d + 1; the terms left
       out are exact zeros */
    /* two points and four parameters at a time in registers (eight independent sums, each in
       the order r = 0, 1, ...: the same result as one sum after another, without waiting on
       each add); a block runs to its last column's rmax, the extra terms being a[r] times
       coef's exact zeros */
    for (int i = 0; i < N; i += 2) {
        const int two = i + 1 < N;
        const double *a = k->A + i * S, *b = two ? a + S : a;
        double *p = k->P + i * n, *q = two ? p + n : k->tmp;
        int d = 0;
        for (; d + 4 <= n; d += 4) {
            double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0, t0 = 0.0, t1 = 0.0, t2 = 0.0, t3 = 0.0;
            int rmax = k->sqrt_mode && d + 5 < S ? d + 5 : S;
            const double *c = coef + d;
            for (int r = 0; r < rmax; r++, c += n) {
                const double ar = a[r], br = b[r];
                s0 += ar * c[0];
                s1 += ar * c[1];
                s2 += ar * c[2];
                s3 += ar * c[3];
                t0 += br * c[0];
                t1 += br * c[1];
                t2 += br * c[2];
                t3 += br * c[3];
            }
            p[d] = s0;
            p[d + 1] = s1;
            p[d + 2] = s2;
            p[d + 3] = s3;
            q[d] = t0;
            q[d + 1] = t1;
            q[d + 2] = t2;
            q[d + 3] = t3;
        }
        for (; d < n; d++) {
            double s = 0.0, t = 0.0;
            int rmax = k->sqrt_mode && d + 2 < S ? d + 2 : S;
            for (int r = 0; r < rmax; r++) {
                s += a[r] * coef[r * n + d];
                t += b[r] * coef[r * n + d];
            }
            p[d] = s;
            q[d] = t;
        }
        for (int j = i; j < i + 1 + two; j++) {
            double *pj = k->P + j * n;
            if (k->add_on)
                for (int d2 = 0; d2 < n; d2++)
                    pj[d2] += k->add[j * n + d2];
            hfltm_row(pj, &rc, k->Y + j * m);
        }
    }
    if (sample) {
        /* the mean row and mean + delta_d e_d rows, for the sensitivities */
        for (int r = 0; r <= n; r++) {
            double *p = k->Ptail + r * n;
            for (int d = 0; d < n; d++)
                p[d] = mean[d];
            if (r > 0)
                p[r - 1] += k->scale[r - 1];
            hfltm_row(p, &rc, k->Ytail + r * m);
        }
    }
    /* 3. projections Ycoef = A# Y, innovation; coef += A# add */
    /* two rows at a time, in registers (each sum in the order i = 0, 1, ...) */
    for (int r = 0; r < S; r += 2) {
        const int two = r + 1 < S;
        const double *ap = k->Ap + r * N, *bp = two ? ap + N : ap, *y = k->Y;
        double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0, t0 = 0.0, t1 = 0.0, t2 = 0.0, t3 = 0.0;
        for (int i = 0; i < N; i++, y += m) {
            const double w = ap[i], v = bp[i];
            s0 += w * y[0];
            s1 += w * y[1];
            s2 += w * y[2];
            s3 += w * y[3];
            t0 += v * y[0];
            t1 += v * y[1];
            t2 += v * y[2];
            t3 += v * y[3];
        }
        double *yc = k->Yc + r * m;
        yc[0] = s0;
        yc[1] = s1;
        yc[2] = s2;
        yc[3] = s3;
        if (two) {
            yc[4] = t0;
            yc[5] = t1;
            yc[6] = t2;
            yc[7] = t3;
        }
    }
    for (int j = 0; j < m; j++) {
        k->pred[j] = k->Yc[j] - k->zoff[j];          /* the strut force: the model's less the bar's */
        k->nu[j] = k->z[j] - k->pred[j];
    }
    if (k->add_on)
        for (int i = 0; i < S * n; i++)
            coef[i] += k->add_coef[i];
    const double *Yh = k->Yc + m;
    /* 4. K = C_py (C_yy + R)^-1 [38], w = (C_yy + R)^-1 nu; R with the accelerometers' noise */
    const int eiv = k->accel_sigma > 0.0;
    if (eiv)
        az_gain(k, mean);
    for (int a = 0; a < m; a++)
        for (int b = 0; b < m; b++) {
            double s = 0.0;
            for (int r = 0; r < H; r++)
                s += Yh[r * m + a] * Yh[r * m + b];
            s = s + (a == b ? k->R[a] : 0.0) + (k->mode_on ? k->mode[a] * k->mode[b] : 0.0);
            if (eiv)
                s += k->sG[a][0] * k->sG[b][0] + k->sG[a][1] * k->sG[b][1] + k->sG[a][2] * k->sG[b][2]
                     + k->sG[a][3] * k->sG[b][3];
            k->Sf[a * m + b] = s;
        }
    for (int d = 0; d < n; d++) {
        double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;
        for (int r = 0; r < H; r++) {
            const double h = hi[r * n + d], *y = Yh + r * m;
            s0 += h * y[0];
            s1 += h * y[1];
            s2 += h * y[2];
            s3 += h * y[3];
        }
        double *c = k->Cpy + d * m;
        c[0] = s0;
        c[1] = s1;
        c[2] = s2;
        c[3] = s3;
    }
    double Lm[64];
    /* decided on the matrix (as the Python step does before LAPACK's solve): a C_yy + R that
       overflowed is a failed solve, whatever a Cholesky of infinities would return */
    int sf_finite = 1;
    for (int i = 0; i < m * m; i++)
        sf_finite = sf_finite && isfinite(k->Sf[i]);
    int info = sf_finite ? chol(k->Sf, Lm, m) : -1;
    double nis = NAN;
    if (info == 0) {
        /* solve S x = b for the n+1 right-hand sides (rows of C_py, and nu), all of them at once:
           X[i][col], the inner loops along the right-hand sides (each element computed in the
           order of one solve after another) */
        double X[m][N_PARAMS_AERO + 1];
        const int nr = n + 1;
        for (int col = 0; col < n; col++)
            for (int i = 0; i < m; i++)
                X[i][col] = k->Cpy[col * m + i];
        for (int i = 0; i < m; i++)
            X[i][n] = k->nu[i];
        for (int i = 0; i < m; i++) {
            for (int p = 0; p < i; p++) {
                const double l = Lm[i * m + p];
                for (int col = 0; col < nr; col++)
                    X[i][col] -= l * X[p][col];
            }
            const double d = Lm[i * m + i];
            for (int col = 0; col < nr; col++)
                X[i][col] /= d;
        }
        for (int i = m - 1; i >= 0; i--) {
            for (int p = i + 1; p < m; p++) {
                const double l = Lm[p * m + i];
                for (int col = 0; col < nr; col++)
                    X[i][col] -= l * X[p][col];
            }
            const double d = Lm[i * m + i];
            for (int col = 0; col < nr; col++)
                X[i][col] /= d;
        }
        for (int col = 0; col < n; col++)
            for (int i = 0; i < m; i++)
                k->K[col * m + i] = X[i][col];
        for (int i = 0; i < m; i++)
            k->w[i] = X[i][n];
        nis = 0.0;
        for (int j = 0; j < m; j++)
            nis += k->nu[j] * k->w[j];
    }
    if (info != 0 || !isfinite(nis)) {
        est_bad_step(k, info);
        return;
    }
    k->nis = nis;
    int flags = k->bound_flag;
    if (sample) {
        /* J = lam J + Jac^T Jac */
        for (int d = 0; d < n; d++) {
            double inv = 1.0 / k->scale[d];
            for (int j = 0; j < m; j++)
                k->jac[d * m + j] = (k->Ytail[(d + 1) * m + j] - k->Ytail[j]) * inv;
        }
        for (int a = 0; a < n; a++)
            for (int b = 0; b < n; b++) {
                double s = 0.0;
                for (int j = 0; j < m; j++)
                    s += k->jac[a * m + j] * k->jac[b * m + j];
                k->J[a * n + b] = k->J[a * n + b] * k->lam_x + s;
            }
        k->jw = k->jw * k->lam_x + 1.0;
    }
    double *K = k->K;                   /* n x m */
    if (nis > k->nis_gate) {
        double f = k->nis_gate / nis;
        for (int i = 0; i < n * m; i++)
            K[i] *= f;
        flags |= F_OUTLIER;
        k->outliers++;
    }
    /* 5. gating [8.2] and excitation */
    if (frozen) {
        flags |= F_FROZEN;
        for (int i = 0; i < n * m; i++)
            K[i] = 0.0;
    } else if (!k->gates_open) {
        for (int d = 0; d < n; d++)
            for (int j = 0; j < m; j++)
                K[d * m + j] *= k->gate[d];
        flags |= F_GATED;
    }
    /* 6. update */
    for (int d = 0; d < n; d++) {
        double s = 0.0;
        for (int j = 0; j < m; j++)
            s += K[d * m + j] * k->nu[j];
        mean[d] += s;
    }
    for (int r = 0; r < H; r++)
        for (int d = 0; d < n; d++) {
            double s = 0.0;
            for (int j = 0; j < m; j++)
                s += Yh[r * m + j] * K[d * m + j];
            k->dhi[r * n + d] = s;
        }
    if (k->sqrt_mode) {
        /* Z = [(I-KH) factor; sqrt(R) K^T; (mode^T K^T); sqrt(Q dt)], P' = Z^T Z, coef[1:] = chol(P')^T */
        for (int i = 0; i < H * n; i++)
            k->dhi[i] = hi[i] - k->dhi[i];          /* Ztop */
        double Kv[N_PARAMS_AERO];               /* K mode: the row of R's extra direction */
        for (int a = 0; a < n; a++) {
            double s = 0.0;
            if (k->mode_on)
                for (int j = 0; j < m; j++)
                    s += k->mode[j] * K[a * m + j];
            Kv[a] = s;
        }
        /* Pc = Z^T Z, lower triangle, accumulated as a sum of outer products of Z's rows (the
           inner loop contiguous; each element still sums Z's rows top to bottom) */
        double *Pc = k->Pc, sk[N_PARAMS_AERO];
        for (int i = 0; i < n * n; i++)
            Pc[i] = 0.0;
        for (int r = 0; r < H; r++) {
            const double *zr = k->dhi + r * n;
            for (int a = 0; a < n; a++) {
                const double za = zr[a];
                double *pa = Pc + a * n;
                for (int b = 0; b <= a; b++)
                    pa[b] += za * zr[b];
            }
        }
        for (int j = 0; j < m; j++) {
            for (int b = 0; b < n; b++)
                sk[b] = k->sqrtR[j] * K[b * m + j];
            for (int a = 0; a < n; a++) {
                double *pa = Pc + a * n;
                for (int b = 0; b <= a; b++)
                    pa[b] += sk[a] * sk[b];
            }
        }
        if (eiv)                            /* (s G)^T K^T: the accelerometers' noise, one row each */
            for (int j = 0; j < 4; j++) {
                for (int b = 0; b < n; b++)
                    sk[b] = K[b * m + 0] * k->sG[0][j] + K[b * m + 1] * k->sG[1][j] + K[b * m + 2] * k->sG[2][j]
                            + K[b * m + 3] * k->sG[3][j];
                for (int a = 0; a < n; a++) {
                    double *pa = Pc + a * n;
                    for (int b = 0; b <= a; b++)
                        pa[b] += sk[a] * sk[b];
                }
            }
        for (int a = 0; a < n; a++) {
            double *pa = Pc + a * n;
            for (int b = 0; b <= a; b++)
                pa[b] += Kv[a] * Kv[b];
            pa[a] += k->rwq[a] * k->rwq[a];
            for (int b = 0; b < a; b++)
                Pc[b * n + a] = pa[b];
        }
        for (int d = 0; d < n; d++)
            k->std[d] = sqrt(k->Pc[d * n + d]);
        if (chol(k->Pc, k->Lc, n) != 0) {
            est_reset_for(k, F_RESET_NOT_PD);
            return;
        }
        for (int r = 0; r < n; r++)
            for (int d = 0; d < n; d++)
                hi[r * n + d] = d >= r ? k->Lc[d * n + r] : 0.0;
    } else {
        for (int i = 0; i < H * n; i++)
            hi[i] -= k->dhi[i];
        for (int d = 0; d < n; d++) {
            double v = 0.0;
            for (int r = 0; r < H; r++)
                v += hi[r * n + d] * hi[r * n + d];
            k->std[d] = sqrt(v);
        }
    }
    double chk = 0.0;
    for (int d = 0; d < n; d++) {
        if (mean[d] < k->lower[d])
            mean[d] = k->lower[d];
        if (mean[d] > k->upper[d])
            mean[d] = k->upper[d];
        chk += k->std[d] * mean[d];
    }
    if (!isfinite(chk)) {
        est_reset_for(k, F_RESET_NONFINITE);
        return;
    }
    long long phase = k->k_est % k->every;
    if (phase == EXCITATION_PHASE)
        est_refresh_excitation(k);
    else if (phase == CONVERGENCE_PHASE)
        est_refresh_convergence(k);
    k->flags = flags;
    k->steps++;
}

/* ------------------------------------------------------------------ pipeline refreshes */
static void refresh_spread(Kernel *k)
{
    const int n = k->n, S = k->S, N = k->N;
    const double *c = k->coef;
    double ms = c[0] + c[1] + c[2] + c[3];
    if (!(ms > 0))
        return;
    double a = (c[2] + c[3]) * k->L / ms, l = (c[1] + c[3]) * k->B / ms;
    if (!isfinite(a))
        return;
    double L = k->L, B = k->B, b = L - a, r = B - l, LB = L * B;
    double share[4] = {b * r / LB, b * l / LB, a * r / LB, a * l / LB};
    for (int i = 0; i < 4; i++)
        k->static_N[i] = G_MPS2 * (ms * share[i] + k->unsprung[i]);
    /* the gPC samples of (m, a, l) and their spread */
    for (int i = 0; i < N; i++) {
        double p[4];
        for (int d = 0; d < 4; d++) {
            double s = 0.0;
            for (int q = 0; q < S; q++)
                s += k->A[i * S + q] * c[q * n + d];
            p[d] = s;
        }
        double m = p[0] + p[1] + p[2] + p[3];
        k->Pm[i] = m;
        k->Pa[i] = (p[2] + p[3]) * L / m;
        k->Pl[i] = (p[1] + p[3]) * B / m;
    }
    double var[3] = {0.0, 0.0, 0.0};
    for (int q = 1; q < S; q++) {
        double s0 = 0.0, s1 = 0.0, s2 = 0.0;
        for (int i = 0; i < N; i++) {
            double w = k->Ap[q * N + i];
            s0 += w * k->Pm[i];
            s1 += w * k->Pa[i];
            s2 += w * k->Pl[i];
        }
        var[0] += s0 * s0;
        var[1] += s1 * s1;
        var[2] += s2 * s2;
    }
    k->sig_m = sqrt(var[0]);
    k->sig_a = sqrt(var[1]);
    k->sig_l = sqrt(var[2]);
    k->have_P = 1;
}

static void refresh_band(Kernel *k, const double *disp)
{
    if (!k->have_P)
        return;
    const int S = k->S, N = k->N;
    double L = k->L, B = k->B, ax = k->u[4], ay = k->u[5];
    double sgn = ay > 0 ? 1.0 : (ay < 0 ? -1.0 : 0.0);
    double eh = 0.0, er = 0.0, phi_g = 0.0;
    if (disp) {
        eh = sgn * (disp[0] + disp[1] + disp[2] + disp[3]) / k->h_s;
        er = sgn * (disp[2] - disp[3]) / B;
        phi_g = G_MPS2 * 0.5 * ((disp[1] - disp[0]) / k->lever[4] + (disp[3] - disp[2]) / k->lever[5]);
    }
    for (int s = 0; s < N; s++) {
        double m = k->Pm[s], kk = m / (L * B);
        double a = k->Pa[s], l = k->Pl[s], b = L - a, r = B - l;
        double share[4] = {-b * kk, b * kk, -a * kk, a * kk};
        double pitch[4] = {-r * (kk * ax), -l * (kk * ax), r * (kk * ax), l * (kk * ax)};
        for (int i = 0; i < 4; i++) {
            const double *cc = k->mc[i];
            k->F3[s * 4 + i] = share[i] * ay * (cc[4] + cc[6] * eh + cc[7] * er) + pitch[i] * cc[5]
                               + share[i] * (phi_g * cc[10]);
        }
    }
    for (int i = 0; i < 4; i++) {
        double v = 0.0;
        for (int q = 1; q < S; q++) {
            double s = 0.0;
            for (int j = 0; j < N; j++)
                s += k->Ap[q * N + j] * k->F3[j * 4 + i];
            v += s * s;
        }
        k->band_std[i] = sqrt(v);
    }
}

/* ------------------------------------------------------------------ mapping [146]-[150] */
/* strut compression velocity (NormalForceMapping.strut_velocity): for the mapping's friction
   feature and, first, the estimator's friction terms */
static void strut_velocity(Kernel *k, const double *azu, const double *disp, double dt, int have_azu)
{
    if (disp && dt > 0) {
        if (!k->have_prev) {
            memcpy(k->prev_d, disp, sizeof(double) * 4);
            k->have_prev = 1;
        }
        double dv[4];
        for (int i = 0; i < 4; i++)
            dv[i] = (disp[i] - k->prev_d[i]) * (1.0 / dt);
        if (have_azu) {
            double kk = dt / STRUT_VEL_TAU_S;
            double ki = dt / (STRUT_VEL_TAU_S * STRUT_VEL_BIAS_S);
            for (int i = 0; i < 4; i++) {
                double e = dv[i] - k->vel[i];
                k->vel_bias[i] -= e * ki;  /* the PI filter's bias (NormalForceMapping.strut_velocity) */
                k->vel[i] = k->vel[i] + e * kk;
                double wp = k->wus[i][1];  /* the unsprung acceleration where the strut meets a beam axle */
                double as = wp != 0.0 ? k->wus[i][0] * azu[i] + wp * azu[PARTNER[i]] : azu[i];
                k->vel[i] = k->vel[i] + (as - k->u[i] - k->vel_bias[i]) * dt;
            }
        } else {
            double alpha = 1.0 - exp(-dt / STRUT_VEL_LOWPASS_S);
            for (int i = 0; i < 4; i++)
                k->vel[i] = k->vel[i] * (1.0 - alpha) + dv[i] * alpha;
        }
        memcpy(k->prev_d, disp, sizeof(double) * 4);
        double sv = k->vel[0] + k->vel[1] + k->vel[2] + k->vel[3]
            + k->vel_bias[0] + k->vel_bias[1] + k->vel_bias[2] + k->vel_bias[3];
        if (sv - sv != 0.0) {            /* second line (NormalForceMapping.strut_velocity) */
            k->map_nonfinite++;
            for (int i = 0; i < 4; i++)
                k->vel[i] = k->vel_bias[i] = 0.0;
            k->have_prev = 0;
        }
    }
    if (k->n >= N_PARAMS_FRICTION)      /* the friction's smooth sign, 0 without displacements */
        for (int i = 0; i < 4; i++) {
            double s = disp ? tanh(k->vel[i] / FRICTION_SIGN_VEL_MPS) : 0.0;
            k->u[6 + i] = s > 0.0 ? s * k->fsg[0] : s * k->fsg[1];
        }
}

static void mapping_map(Kernel *k, const double *azu, const double *disp, double dt, double yaw,
                        int have_azu)
{
    static const double g4[4] = {G_MPS2, G_MPS2, G_MPS2, G_MPS2};
    const double *az = have_azu ? azu : g4;
    const double *sf = k->z;
    /* yaw acceleration */
    double racc = 0.0;
    if (yaw == yaw && dt > 0) {
        if (k->prev_r != k->prev_r)
            k->prev_r = yaw;
        double alpha = 1.0 - exp(-dt / 0.02);
        k->racc += alpha * ((yaw - k->prev_r) / dt - k->racc);
        k->prev_r = yaw;
        if (k->racc - k->racc != 0.0) {  /* second line (NormalForceMapping.yaw_acceleration) */
            k->map_nonfinite++;
            k->racc = 0.0;
            k->prev_r = NAN;
        }
        racc = k->racc;
    }
    double L = k->L, B = k->B, ax = k->u[4], ay = k->u[5];
    double m = k->ms, a = k->a_m, l = k->l_m;
    if (k->lever[0] != 0.0) {           /* the IMU's ax, ay at the CG (mapping.acc_at_cg) */
        const double *lv = k->lever, *azb = k->u;
        double rx = a - lv[1], ry = lv[2] - (0.5 * B - l), rz = lv[3];
        double phidd = 0.5 * ((azb[0] - azb[1]) / lv[4] + (azb[2] - azb[3]) / lv[5]);
        double thdd = ((azb[2] + azb[3]) - (azb[0] + azb[1])) / (2.0 * L);
        ax = ax - thdd * rz;
        ay = ay + phidd * rz;
        if (yaw == yaw) {
            double r2 = yaw * yaw;
            ax += r2 * rx + racc * ry;
            ay += r2 * ry - racc * rx;
        }
    }
    k->acc_cg[0] = ax;
    k->acc_cg[1] = ay;
    double b = L - a, r = B - l, kk = m / (L * B);
    double share[4] = {-b * kk, b * kk, -a * kk, a * kk};
    double pitch[4] = {-r * kk * ax, -l * kk * ax, r * kk * ax, l * kk * ax};
    double sgn = ay > 0 ? 1.0 : (ay < 0 ? -1.0 : 0.0);
    double eh = 0.0, er = 0.0, phi_g = 0.0, fr[4] = {0.0, 0.0, 0.0, 0.0}, tw[4] = {0.0, 0.0, 0.0, 0.0};
    if (disp) {
        eh = sgn * (disp[0] + disp[1] + disp[2] + disp[3]) / k->h_s;
        er = sgn * (disp[2] - disp[3]) / B;
        for (int i = 0; i < 4; i++) {
            fr[i] = tanh(k->vel[i] / FRICTION_VEL_MPS);
            tw[i] = disp[i] - disp[PARTNER[i]];
        }
        phi_g = G_MPS2 * 0.5 * ((disp[1] - disp[0]) / k->lever[4] + (disp[3] - disp[2]) / k->lever[5]);
    }
    static const double SY[4] = {-1.0, 1.0, -1.0, 1.0};
    /* beyond the calibration's lateral range, toward the description (mapping.calibration_weight) */
    double (*mc)[NF] = k->mc, blend[4][NF];
    double R = k->ay_range;
    if (R > 0.0 && fabs(ay) > R) {
        double w = 1.0 - (fabs(ay) - R) / (CAL_BLEND_SPAN * R);
        w = w > 0.0 ? w : 0.0;
        for (int i = 0; i < 4; i++)
            for (int f = 0; f < NF; f++)
                blend[i][f] = k->mc_prior[i][f] + w * (k->mc[i][f] - k->mc_prior[i][f]);
        mc = blend;
    }
    for (int i = 0; i < 4; i++) {
        const double *c = mc[i];
        int j = PARTNER[i];
        double ro = share[i] * ay;
        double ul = SY[i] * (k->unsprung[i] + k->unsprung[j]) / B;
        k->force[i] = c[0] * sf[i] + c[1] * sf[j] + c[2] * az[i] + c[3] * az[j] + c[4] * ro + c[5] * pitch[i]
                      + c[6] * ro * eh + c[7] * ro * er + c[8] * fr[i] + c[9] * racc + c[10] * share[i] * phi_g
                      + c[11] * tw[i] + c[12] * ul * ay + c[13];
        /* the estimator's friction force, where the description has none, once that corner's
           friction has converged (before, the prior or a first swing's guess) */
        if (k->n >= N_PARAMS_FRICTION && k->converged[ROW_F[i]])
            k->force[i] += k->fgain[i] * (k->coef[ROW_F[i]] * k->u[6 + i]);
    }
    /* the tyres' roll from these forces joins the body roll of the gravity term (mapping.py's
       map: phi_t = phi_0 + kappa phi_t, solved) */
    double tg = k->tyre_roll_gain;
    if (tg != 0.0) {
        const double *mu = k->unsprung, *F = k->force;
        double kd = G_MPS2 * kk * (2.0 * l - B);
        double phi0 = tg * ((F[1] - F[0] - kd * b - G_MPS2 * (mu[1] - mu[0]))
                            + (F[3] - F[2] - kd * a - G_MPS2 * (mu[3] - mu[2])));
        double gk[4];
        for (int i = 0; i < 4; i++)
            gk[i] = mc[i][10] * share[i] * G_MPS2;
        double den = 1.0 - tg * (gk[1] - gk[0] + gk[3] - gk[2]);
        if (den > 0.5) {
            double phi_t = phi0 / den;
            for (int i = 0; i < 4; i++)
                k->force[i] += gk[i] * phi_t;
        }
    }
}

/* ------------------------------------------------------------------ stability monitor */
static void monitor_reset(Kernel *k)
{
    k->m_init = 0;
    k->level = LV_INVALID;
    k->since = 0.0;
    for (int i = 0; i < 4; i++) {
        k->traction_t[i] = 0.0;
        k->above_t[i] = 0.0;
    }
    k->dt_cached = -1.0;
}

static double ltr_floor(const Kernel *k, int level)
{
    switch (level) {
    case LV_CRITICAL: return k->critical_ltr;
    case LV_WARNING: return k->warning_ltr;
    case LV_CAUTION: return k->caution_ltr;
    default: return 0.0;
    }
}

static int level_slot(int level) { return level == LV_INVALID ? 4 : level; }

/* a step that cannot be judged: counted, INVALID at once (StabilityMonitor._refuse); 1 if the level changed */
static int monitor_refuse(Kernel *k)
{
    k->mon_nonfinite++;
    for (int i = 0; i < 4; i++) {
        k->traction_t[i] = 0.0;
        k->traction[i] = 0;
    }
    for (int i = 0; i < 4; i++)
        k->above_t[i] = 0.0;
    if (k->level != LV_INVALID) {
        k->level = LV_INVALID;
        k->since = 0.0;
        k->entries[level_slot(LV_INVALID)]++;
        return 1;
    }
    return 0;
}

/* returns 1 when the level changed */
static int monitor_step(Kernel *k, double dt, double ay, double roll, double l_m, double r_m,
                        double sigma_l, int valid)
{
    const double *fin = k->force;
    double sf = fin[0] + fin[1] + fin[2] + fin[3];
    if (sf - sf != 0.0)                  /* a force not finite: not judged, filters untouched */
        return monitor_refuse(k);
    if (!k->m_init) {
        for (int i = 0; i < 4; i++) {
            k->fl[i] = fin[i];
            k->prevl[i] = fin[i];
            k->dfl[i] = 0.0;
        }
        k->ayf = k->prev_ay = ay;
        k->day = 0.0;
        k->gain = 2.0 * k->cg_h / (k->B * G_MPS2);
        k->m_init = 1;
    }
    if (dt != k->dt_cached) {
        k->dt_cached = dt;
        k->a_f = 1.0 - exp(-2.0 * M_PI * k->force_hz * dt);
        k->a_d = 1.0 - exp(-2.0 * M_PI * k->rate_hz * dt);
    }
    double a_f = k->a_f, a_d = k->a_d, inv_dt = dt > 0 ? 1.0 / dt : 0.0;
    double *f = k->fl, *df = k->dfl, *prev = k->prevl;
    for (int i = 0; i < 4; i++) {
        double fi = f[i] + a_f * (fin[i] - f[i]);
        df[i] += a_d * ((fi - prev[i]) * inv_dt - df[i]);
        prev[i] = fi;
        f[i] = fi;
    }
    double ayf = k->ayf + a_f * (ay - k->ayf);
    k->day += a_d * ((ayf - k->prev_ay) * inv_dt - k->day);
    k->prev_ay = k->ayf = ayf;
    sf = f[0] + f[1] + f[2] + f[3] + df[0] + df[1] + df[2] + df[3] + ayf + k->day;
    if (sf - sf != 0.0) {                /* the filters went non-finite: start them again */
        k->m_init = 0;
        return monitor_refuse(k);
    }
    for (int i = 0; i < 4; i++)
        k->sforce[i] = f[i];
    double w = f[0] + f[1] + f[2] + f[3];
    k->ltr = w > 0 ? (f[1] + f[3] - f[0] - f[2]) / w : 0.0;
    double wf = f[0] + f[1], wr = f[2] + f[3];
    k->ltr_f = wf > 0 ? (f[1] - f[0]) / wf : 0.0;
    k->ltr_r = wr > 0 ? (f[3] - f[2]) / wr : 0.0;
    double h = k->cg_h;
    k->ssf = k->B / (2.0 * h);
    double Ay = ay / G_MPS2;
    if (Ay >= 0) {
        k->thr = r_m / h - roll;
        k->thr_low = (r_m - 2.0 * sigma_l) / h - roll;
    } else {
        k->thr = l_m / h + roll;
        k->thr_low = (l_m - 2.0 * sigma_l) / h + roll;
    }
    k->margin = k->thr_low > 0 ? fabs(Ay) / k->thr_low : INFINITY;
    int trend = k->ttl_model == 0;
    double ttr = INFINITY;
    if (trend) {                         /* StabilityMonitor.step: ay settling, tyre limit */
        if (fabs(ayf) > 2.0 && k->ltr * ayf > 0) {
            double g = k->ltr / ayf;
            k->gain += (1.0 - exp(-M_PI * dt)) * (g - k->gain);
        }
        double gain = k->gain, y = fabs(ayf), yd = ayf >= 0 ? k->day : -k->day;
        double lift_ay = gain > 1e-3 ? 1.0 / gain : INFINITY;
        if (fabs(k->ltr) >= 1.0 || y >= lift_ay) {
            ttr = 0.0;
        } else if (yd > 0.0) {
            double tau = k->ttl_tau, y_inf = y + yd * tau, cap = k->tyre_mu * G_MPS2;
            if (y_inf > cap)
                y_inf = cap;
            if (y_inf > lift_ay)
                ttr = -tau * log(1.0 - (lift_ay - y) / (yd * tau));
        }
    }
    int unl0 = ayf >= 0 ? 0 : 1;         /* the unloading side: wheels unl0 and unl0 + 2 */
    double min_frac = 1.0, ttl_min = INFINITY;
    for (int i = 0; i < 4; i++) {
        double s = k->static_N[i];
        double frac = s > 0 ? f[i] / s : 1.0;
        if (frac < min_frac)
            min_frac = frac;
        double ttl = INFINITY;
        if (trend) {
            if (i == unl0 || i == unl0 + 2)
                ttl = ttr;
        } else if (frac < k->ttl_load_frac && df[i] < 0.0)
            ttl = (f[i] > 0 ? f[i] : 0.0) / -df[i];
        k->ttl[i] = ttl;
        if (ttl < ttl_min)
            ttl_min = ttl;
        int low = frac < k->traction_load_frac || ttl < k->caution_ttl;
        k->traction_t[i] = low ? k->traction_t[i] + dt : 0.0;
        k->traction[i] = valid && k->traction_t[i] >= k->enter_s;
    }
    k->min_frac = min_frac;
    double a = fabs(k->ltr), min_frac_r, ttl_r;
    if (a < k->ltr_context) {            /* the trend's lift counts at any LTR (StabilityMonitor.step) */
        min_frac_r = 1.0;
        ttl_r = trend ? ttl_min : INFINITY;
    } else {
        min_frac_r = min_frac;
        ttl_r = ttl_min;
    }
    int target;
    if (!valid)
        target = LV_INVALID;
    else if (a >= k->critical_ltr || min_frac_r < k->critical_load_frac || ttl_r <= k->critical_ttl)
        target = LV_CRITICAL;
    else if (a >= k->warning_ltr || ttl_r <= k->warning_ttl)
        target = LV_WARNING;
    else if (a >= k->caution_ltr || ttl_r <= k->caution_ttl)
        target = LV_CAUTION;
    else
        target = LV_NONE;
    k->since += dt;
    int cur = k->level, nw, debounced = 0;
    for (int lv = 1; lv <= 3; lv++) {   /* per level: time the target has been at or above it */
        k->above_t[lv] = (target != LV_INVALID && target >= lv) ? k->above_t[lv] + dt : 0.0;
        if (k->above_t[lv] >= k->enter_s)
            debounced = lv;
    }
    if (target == LV_INVALID) {
        nw = target;
    } else if (cur == LV_INVALID) {
        nw = debounced;
    } else if (debounced > cur) {
        nw = debounced;
    } else if (target < cur) {
        int hyst_ok = a < ltr_floor(k, cur) - k->ltr_hyst;
        nw = (k->since >= k->hold_s && hyst_ok) ? target : cur;
    } else {
        nw = cur;
    }
    if (nw != cur) {
        k->level = nw;
        k->since = 0.0;
        k->entries[level_slot(nw)]++;
        return 1;
    }
    return 0;
}

/* ------------------------------------------------------------------ one pipeline step */
static int pipeline_step(Kernel *k, const double *azu, const double *disp, double dt, int inputs_valid,
                         double yaw, int frozen, double speed)
{
    strut_velocity(k, azu, disp, dt, azu != NULL);
    if (k->n == N_PARAMS_AERO)          /* the speed; a missing or non-finite one: no term (as Python) */
        k->u[10] = isfinite(speed) ? speed : 0.0;
    if (k->bar_on)                      /* the bars' force on the body (0 without displacements) */
        for (int i = 0; i < 4; i++)
            k->zoff[i] = disp ? k->bar[i] * (disp[i] - disp[PARTNER[i]]) : 0.0;
    est_step(k, frozen);
    k->k_pipe++;
    const double *c = k->coef;
    double ms = c[0] + c[1] + c[2] + c[3];
    k->ms = ms;
    k->a_m = ms > 0 ? (c[2] + c[3]) * k->L / ms : NAN;                    /* [124] */
    k->l_m = ms > 0 ? (c[1] + c[3]) * k->B / ms : NAN;                    /* [125] */
    long long phase = k->k_pipe % REFRESH_EVERY;
    if (phase == SPREAD_PHASE)
        refresh_spread(k);
    else if (phase == BAND_PHASE)
        refresh_band(k, disp);
    mapping_map(k, azu, disp, dt, yaw, azu != NULL);
    double roll = 0.0;
    if (disp)
        roll = 0.5 * ((disp[1] - disp[0]) / k->lever[4] + (disp[3] - disp[2]) / k->lever[5]);  /* body_roll_rad */
    if (k->resets != k->resets_seen) {
        k->resets_seen = k->resets;
        k->latched = 0;
    }
    if (k->converged[0] && k->converged[1] && k->converged[2] && k->converged[3]) {
        k->latched = 1;
    } else if (k->latched) {
        double mx = k->std[0];
        for (int i = 1; i < 4; i++)
            if (k->std[i] > mx)
                mx = k->std[i];
        if (mx > k->std_limit)
            k->latched = 0;
    }
    k->valid = inputs_valid && k->latched;
    return monitor_step(k, dt, k->u[5], roll, k->l_m, k->B - k->l_m, k->sig_l, k->valid);
}

static void report(Kernel *k)
{
    double *s = k->sc;
    s[SC_NIS] = k->nis;
    s[SC_MONITOR_NONFINITE] = (double)k->mon_nonfinite;
    s[SC_MAPPING_NONFINITE] = (double)k->map_nonfinite;
    s[SC_FLAGS] = k->flags;
    s[SC_STEPS] = (double)k->steps;
    s[SC_SKIPPED] = (double)k->skipped;
    s[SC_RESETS] = (double)k->resets;
    s[SC_OUTLIERS] = (double)k->outliers;
    s[SC_SPRUNG_MASS_KG] = k->ms;
    s[SC_A_M] = k->a_m;
    s[SC_L_M] = k->l_m;
    s[SC_SIGMA_M_KG] = k->sig_m;
    s[SC_SIGMA_A_M] = k->sig_a;
    s[SC_SIGMA_L_M] = k->sig_l;
    s[SC_VALID] = k->valid;
    s[SC_LEVEL] = k->level;
    s[SC_LTR] = k->ltr;
    s[SC_LTR_FRONT] = k->ltr_f;
    s[SC_LTR_REAR] = k->ltr_r;
    s[SC_SSF] = k->ssf;
    s[SC_THRESHOLD_G] = k->thr;
    s[SC_THRESHOLD_LOW_G] = k->thr_low;
    s[SC_MARGIN] = k->margin;
    s[SC_MIN_LOAD_FRAC] = k->min_frac;
    s[SC_LATCHED] = k->latched;
    s[SC_YAW_ACC] = k->racc;
}

/* ------------------------------------------------------------------ Python surface */
static void Kernel_dealloc(Kernel *k)
{
    for (int i = 0; i < k->nbufs; i++)
        PyBuffer_Release(&k->bufs[i]);
    free(k->P);
    Py_TYPE(k)->tp_free((PyObject *)k);
}

static int Kernel_init(Kernel *k, PyObject *args, PyObject *kw)
{
    PyObject *spec;
    if (!PyArg_ParseTuple(args, "O!", &PyDict_Type, &spec))
        return -1;
    if (k->nbufs) {
        PyErr_SetString(PyExc_RuntimeError, "Kernel is initialised once");
        return -1;
    }
    spec_reads = 0;
    if (spec_i(spec, "n", &k->n) || spec_i(spec, "m", &k->m) || spec_i(spec, "S", &k->S) ||
        spec_i(spec, "N", &k->N) || spec_i(spec, "sqrt_mode", &k->sqrt_mode) ||
        spec_i(spec, "add_on", &k->add_on) || spec_i(spec, "vif_on", &k->vif_on) ||
        spec_i(spec, "decim", &k->decim) || spec_i(spec, "every", &k->every) ||
        spec_i(spec, "conv_rows", &k->conv_rows) ||
        spec_i(spec, "ttl_model", &k->ttl_model))
        return -1;
    int n = k->n, m = k->m, S = k->S, N = k->N;
    if ((n != N_PARAMS_BASE && n != N_PARAMS_INERTIA && n != N_PARAMS_FRICTION && n != N_PARAMS_AERO) || m != 4 || S < 1 || N < S || k->decim < 1 || k->every < 1 || k->conv_rows < 2 || (k->sqrt_mode && S - 1 != n)) {
        PyErr_Format(PyExc_ValueError, "kernel: unsupported dimensions n=%d m=%d S=%d N=%d", n, m, S, N);
        return -1;
    }
    void *p;
#define BUF(name, cnt, isz, wr, field) \
    if (spec_buf(k, spec, name, cnt, isz, wr, &p)) return -1; \
    k->field = p;
    BUF("prior", S * n, 8, 0, prior)
    BUF("A", N * S, 8, 0, A)
    BUF("A_pinv", S * N, 8, 0, Ap)
    BUF("add", N * n, 8, 0, add)
    BUF("add_coef", S * n, 8, 0, add_coef)
    BUF("scale", n, 8, 0, scale)
    BUF("R", m, 8, 0, R)
    BUF("sqrtR", m, 8, 0, sqrtR)
    BUF("meas_mode", m, 8, 0, mode)
    BUF("rwq", n, 8, 0, rwq)
    BUF("lower", n, 8, 0, lower)
    BUF("upper", n, 8, 0, upper)
    BUF("rms_min2", n, 8, 0, rms_min2)
    BUF("ivif_min", n, 8, 0, ivif_min)
    BUF("in_vif", n, 8, 0, in_vif)
    BUF("conv_drift", n, 8, 0, conv_drift)
    BUF("conv_std", n, 8, 0, conv_std)
    BUF("coef", S * n, 8, 1, coef)
    BUF("u", n == N_PARAMS_AERO ? N_INPUTS_AERO : n == N_PARAMS_FRICTION ? N_INPUTS_FRICTION : N_INPUTS_BASE, 8, 1, u)
    BUF("z", m, 8, 1, z)
    BUF("std", n, 8, 1, std)
    BUF("predicted", m, 8, 1, pred)
    BUF("innovation", m, 8, 1, nu)
    BUF("converged", n, 1, 1, converged)
    BUF("excited", n, 1, 1, excited)
    BUF("J", n * n, 8, 1, J)
    BUF("conv_hist", k->conv_rows * n, 8, 1, hist)
    BUF("static", 4, 8, 1, static_N)
    BUF("force", 4, 8, 1, force)
    BUF("band_std", 4, 8, 1, band_std)
    BUF("ttl", 4, 8, 1, ttl)
    BUF("sforce", 4, 8, 1, sforce)
    BUF("traction", 4, 1, 1, traction)
    BUF("entries", 8, 8, 1, entries)
    BUF("sc", SC_N, 8, 1, sc)
#undef BUF
    k->mode_on = 0;
    for (int j = 0; j < m; j++)
        k->mode_on = k->mode_on || k->mode[j] != 0.0;
    const double *mc, *unspr;
    if (spec_buf(k, spec, "map_coef", 4 * NF, 8, 0, &p)) return -1;
    mc = p;
    if (spec_buf(k, spec, "map_prior_coef", 4 * NF, 8, 0, &p)) return -1;
    for (int i = 0; i < 4; i++)
        for (int f = 0; f < NF; f++)
            k->mc_prior[i][f] = ((const double *)p)[i * NF + f];
    if (spec_buf(k, spec, "map_friction_gain", 4, 8, 0, &p)) return -1;
    memcpy(k->fgain, p, sizeof(double) * 4);
    if (spec_buf(k, spec, "unsprung", 4, 8, 0, &p)) return -1;
    unspr = p;
    if (spec_buf(k, spec, "bar", 4, 8, 0, &p)) return -1;
    memcpy(k->bar, p, sizeof(double) * 4);
    k->bar_on = 0;
    for (int i = 0; i < 4; i++) {
        k->zoff[i] = 0.0;
        k->bar_on = k->bar_on || k->bar[i] != 0.0;
    }
    if (spec_buf(k, spec, "imu_lever", 6, 8, 0, &p)) return -1;
    memcpy(k->lever, p, sizeof(double) * 6);
    if (spec_buf(k, spec, "unsprung_at_strut", 8, 8, 0, &p)) return -1;
    memcpy(k->wus, p, sizeof(double) * 8);
    if (spec_buf(k, spec, "friction_sign_gain", 2, 8, 0, &p)) return -1;
    memcpy(k->fsg, p, sizeof(double) * 2);
    for (int i = 0; i < 4; i++) {
        for (int f = 0; f < NF; f++)
            k->mc[i][f] = mc[i * NF + f];
        k->unsprung[i] = unspr[i];
    }
    if (spec_f(spec, "nis_gate", &k->nis_gate) || spec_f(spec, "accel_noise", &k->accel_sigma) ||
        spec_f(spec, "tyre_roll_gain", &k->tyre_roll_gain) || spec_f(spec, "map_ay_range", &k->ay_range) ||
        spec_f(spec, "lam_x", &k->lam_x) ||
        spec_f(spec, "L", &k->L) || spec_f(spec, "B", &k->B) ||
        spec_f(spec, "std_limit", &k->std_limit) || spec_f(spec, "dt_nom", &k->dt_nom) ||
        spec_f(spec, "h_s", &k->h_s) ||
        spec_f(spec, "caution_ltr", &k->caution_ltr) || spec_f(spec, "warning_ltr", &k->warning_ltr) ||
        spec_f(spec, "critical_ltr", &k->critical_ltr) || spec_f(spec, "caution_ttl_s", &k->caution_ttl) ||
        spec_f(spec, "warning_ttl_s", &k->warning_ttl) ||
        spec_f(spec, "critical_load_frac", &k->critical_load_frac) ||
        spec_f(spec, "critical_ttl_s", &k->critical_ttl) || spec_f(spec, "ltr_context", &k->ltr_context) ||
        spec_f(spec, "traction_load_frac", &k->traction_load_frac) ||
        spec_f(spec, "ttl_load_frac", &k->ttl_load_frac) || spec_f(spec, "ltr_hysteresis", &k->ltr_hyst) ||
        spec_f(spec, "hold_s", &k->hold_s) || spec_f(spec, "enter_s", &k->enter_s) ||
        spec_f(spec, "force_filter_hz", &k->force_hz) || spec_f(spec, "rate_filter_hz", &k->rate_hz) ||
        spec_f(spec, "cg_height_m", &k->cg_h) || spec_f(spec, "ttl_tau_s", &k->ttl_tau) ||
        spec_f(spec, "tyre_mu", &k->tyre_mu))
        return -1;
    if (spec_reads != PyDict_Size(spec)) {
        PyErr_Format(PyExc_ValueError, "kernel spec: %zd keys given, %zd read: a key the C step does not know",
                     PyDict_Size(spec), spec_reads);
        return -1;
    }
    /* one block of scratch */
    size_t need = (size_t)N * n + (size_t)N * m + (size_t)S * m + (size_t)(n + 1) * n + (size_t)(n + 1) * m
                  + (size_t)n * m * 2 + (size_t)m * m + m + (size_t)(S - 1) * n + (size_t)n * n * 4
                  + (size_t)n * m + n + (size_t)N * 3 + (size_t)N * 4 + 64;
    double *blk = calloc(need, sizeof(double));
    if (!blk) {
        PyErr_NoMemory();
        return -1;
    }
    double *q = blk;
#define TAKE(field, cnt) k->field = q; q += (cnt);
    TAKE(P, N * n) TAKE(Y, N * m) TAKE(Yc, S * m) TAKE(Ptail, (n + 1) * n) TAKE(Ytail, (n + 1) * m)
    TAKE(Cpy, n * m) TAKE(K, n * m) TAKE(Sf, m * m) TAKE(w, m) TAKE(dhi, (S - 1) * n) TAKE(Pc, n * n)
    TAKE(Lc, n * n) TAKE(Jn, n * n) TAKE(Linv, n * n) TAKE(jac, n * m) TAKE(tmp, n) TAKE(Pm, N) TAKE(Pa, N)
    TAKE(Pl, N) TAKE(F3, N * 4) TAKE(gate, n)
#undef TAKE
    /* the state the Python objects start from (RegressionGpcEkf.reset, StabilityMonitor.reset) */
    k->k_est = 0;
    k->jw = 0.0;
    k->gates_open = 0;
    k->bound_flag = 0;
    k->steps = k->skipped = k->resets = k->outliers = 0;
    k->nis = NAN;
    k->flags = 0;
    k->k_pipe = 0;
    k->latched = 0;
    k->resets_seen = 0;
    k->ms = k->a_m = k->l_m = k->sig_m = k->sig_a = k->sig_l = NAN;
    k->valid = 0;
    k->have_P = 0;
    k->have_prev = 0;
    k->prev_r = NAN;
    k->racc = 0.0;
    k->ltr = k->ltr_f = k->ltr_r = k->ssf = 0.0;
    k->thr = k->thr_low = NAN;
    k->margin = 0.0;
    k->min_frac = 1.0;
    monitor_reset(k);
    est_reset(k);
    refresh_spread(k);
    report(k);
    return 0;
}

/* a row of float64 values from a contiguous buffer, or None; `exact`: exactly `n` of them (the
   model inputs and strut forces, which numpy's copyto would otherwise have shape-checked), else
   at least `n` */
static int get_row(PyObject *o, Py_buffer *v, int *held, const char *name, Py_ssize_t n, int exact)
{
    *held = 0;
    if (o == Py_None)
        return 0;
    if (PyObject_GetBuffer(o, v, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0)
        return -1;
    *held = 1;
    if (v->itemsize != 8 || (exact ? v->len != 8 * n : v->len < 8 * n) || !v->format || strchr(v->format, 'd') == NULL) {
        PyErr_Format(PyExc_TypeError, "%s: expected %s%zd contiguous float64 values", name, exact ? "" : "at least ", n);
        return -1;
    }
    return 0;
}

/* the scalar report as Python objects: (level changed, then each SC field in order, as an int,
   a bool or a float by SC_KINDS); rt.kernel.sync unpacks it */
static PyObject *report_tuple(Kernel *k, int changed)
{
    PyObject *t = PyTuple_New(SC_N + 1);
    if (!t)
        return NULL;
    PyTuple_SET_ITEM(t, 0, PyBool_FromLong(changed));
    static const char kinds[] = SC_KINDS;
    for (int i = 0; i < SC_N; i++) {
        double v = k->sc[i];
        PyObject *o = kinds[i] == 'i' ? PyLong_FromLongLong((long long)v)
                    : kinds[i] == 'b' ? PyBool_FromLong(v != 0.0) : PyFloat_FromDouble(v);
        if (!o) {
            Py_DECREF(t);
            return NULL;
        }
        PyTuple_SET_ITEM(t, i + 1, o);
    }
    return t;
}

/* report(changed) -> that tuple for the state as it is (after a reset, or run_rows) */
static PyObject *Kernel_report(Kernel *k, PyObject *arg)
{
    int changed = PyObject_IsTrue(arg);
    if (changed < 0)
        return NULL;
    return report_tuple(k, changed);
}

/* step(u | None, z | None, azu | None, disp | None, dt, inputs_valid, yaw (NaN: none), frozen,
        speed (NaN: none)) -> the report tuple (report_tuple).  u (the 6 measured inputs) and z (the 4 strut forces) are copied
   into the estimator's buffers first; None: already written there (Pipeline.step_in_place).
   Nothing is copied or stepped unless every argument is accepted. */
static PyObject *Kernel_step(Kernel *k, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 9) {
        PyErr_SetString(PyExc_TypeError, "step(u, z, azu, disp, dt, inputs_valid, yaw, frozen, speed)");
        return NULL;
    }
    double dt = PyFloat_AsDouble(args[4]);
    double yaw = PyFloat_AsDouble(args[6]);
    double speed = PyFloat_AsDouble(args[8]);
    if (PyErr_Occurred())
        return NULL;
    int valid = PyObject_IsTrue(args[5]), frozen = PyObject_IsTrue(args[7]);
    if (valid < 0 || frozen < 0)
        return NULL;
    Py_buffer vu, vz, va, vd;
    int hu = 0, hz = 0, ha = 0, hd = 0;
    PyObject *ret = NULL;
    if (get_row(args[0], &vu, &hu, "u", N_INPUTS_BASE, 1) || get_row(args[1], &vz, &hz, "z", 4, 1) ||
        get_row(args[2], &va, &ha, "az_unsprung", 4, 0) || get_row(args[3], &vd, &hd, "disp", 4, 0))
        goto done;
    if (hu)
        memcpy(k->u, vu.buf, sizeof(double) * N_INPUTS_BASE);
    if (hz)
        memcpy(k->z, vz.buf, sizeof(double) * 4);
    int changed = pipeline_step(k, ha ? va.buf : NULL, hd ? vd.buf : NULL, dt, valid, yaw, frozen, speed);
    report(k);
    ret = report_tuple(k, changed);
done:
    if (hu) PyBuffer_Release(&vu);
    if (hz) PyBuffer_Release(&vz);
    if (ha) PyBuffer_Release(&va);
    if (hd) PyBuffer_Release(&vd);
    return ret;
}

typedef struct { Py_buffer v; int held; } Arg;

static int get_arr(PyObject *o, Arg *a, Py_ssize_t rows, Py_ssize_t cols, int itemsize, int writable,
                   int optional, const char *name)
{
    a->held = 0;
    if (o == Py_None && optional)
        return 0;
    if (PyObject_GetBuffer(o, &a->v, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0)) < 0)
        return -1;
    a->held = 1;
    if (a->v.itemsize != itemsize || a->v.len != rows * cols * itemsize) {
        PyErr_Format(PyExc_ValueError, "run_rows: %s must be %zd x %zd of itemsize %d", name, rows, cols,
                     itemsize);
        return -1;
    }
    return 0;
}

/* run_rows(U, Z, AZU|None, D|None, YR|None, DT, k0, k1, first, every, rec, pred, nforce, level, traction,
 *          SP|None)
 * Steps rows k0..k1-1 (inputs always valid, as rt analyze runs them) and writes per-row outputs;
 * every `every`-th row from `first` goes into rec (REC_N columns). Returns the entries changes. */
static PyObject *Kernel_run_rows(Kernel *k, PyObject *args)
{
    PyObject *oU, *oZ, *oA, *oD, *oY, *oT, *oRec, *oPred, *oNf, *oLv, *oTr, *oS;
    Py_ssize_t k0, k1, first, every;
    if (!PyArg_ParseTuple(args, "OOOOOOnnnnOOOOOO", &oU, &oZ, &oA, &oD, &oY, &oT, &k0, &k1, &first, &every,
                          &oRec, &oPred, &oNf, &oLv, &oTr, &oS))
        return NULL;
    Arg aU = {0}, aZ = {0}, aA = {0}, aD = {0}, aY = {0}, aT = {0}, aRec = {0}, aPred = {0}, aNf = {0},
        aLv = {0}, aTr = {0}, aS = {0};
    PyObject *ret = NULL;
    Py_buffer probe;
    if (PyObject_GetBuffer(oT, &probe, PyBUF_C_CONTIGUOUS) < 0)
        return NULL;
    Py_ssize_t T = probe.len / 8;
    PyBuffer_Release(&probe);
    if (PyObject_GetBuffer(oRec, &probe, PyBUF_C_CONTIGUOUS) < 0)
        return NULL;
    Py_ssize_t nrec = probe.len / (8 * REC_N);
    PyBuffer_Release(&probe);
    if (every < 1 || k0 < 0 || k1 > T || k0 > k1 || first < 0) {
        PyErr_SetString(PyExc_ValueError, "run_rows: bad row range");
        return NULL;
    }
    if (get_arr(oU, &aU, T, 6, 8, 0, 0, "U") || get_arr(oZ, &aZ, T, 4, 8, 0, 0, "Z") ||
        get_arr(oA, &aA, T, 4, 8, 0, 1, "AZU") || get_arr(oD, &aD, T, 4, 8, 0, 1, "D") ||
        get_arr(oY, &aY, T, 1, 8, 0, 1, "YR") || get_arr(oT, &aT, T, 1, 8, 0, 0, "DT") ||
        get_arr(oRec, &aRec, nrec, REC_N, 8, 1, 0, "rec") || get_arr(oPred, &aPred, T, 4, 8, 1, 0, "pred") ||
        get_arr(oNf, &aNf, T, 4, 8, 1, 0, "nforce") || get_arr(oLv, &aLv, T, 1, 1, 1, 0, "level") ||
        get_arr(oTr, &aTr, T, 4, 1, 1, 0, "traction") || get_arr(oS, &aS, T, 1, 8, 0, 1, "SP"))
        goto done;
    const double *U = aU.v.buf, *Z = aZ.v.buf, *AZ = aA.held ? aA.v.buf : NULL, *D = aD.held ? aD.v.buf : NULL,
                 *YR = aY.held ? aY.v.buf : NULL, *DT = aT.v.buf, *SP = aS.held ? aS.v.buf : NULL;
    double *rec = aRec.v.buf, *pred = aPred.v.buf, *nf = aNf.v.buf;
    signed char *lv = aLv.v.buf;
    unsigned char *tr = aTr.v.buf;
    int n = k->n;
    long changes = 0;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t r = k0; r < k1; r++) {
        memcpy(k->u, U + r * 6, sizeof(double) * 6);
        memcpy(k->z, Z + r * 4, sizeof(double) * 4);
        changes += pipeline_step(k, AZ ? AZ + r * 4 : NULL, D ? D + r * 4 : NULL, DT[r], 1,
                                 YR ? YR[r] : NAN, 0, SP ? SP[r] : NAN);
        for (int i = 0; i < 4; i++) {
            pred[r * 4 + i] = k->pred[i];
            nf[r * 4 + i] = k->force[i];
            tr[r * 4 + i] = k->traction[i];
        }
        lv[r] = (signed char)k->level;
        if (r >= first && (r - first) % every == 0) {
            Py_ssize_t j = (r - first) / every;
            if (j < nrec) {
                double *o = rec + j * REC_N;
                for (int d = 0; d < n; d++) {
                    o[REC_MEAN + d] = k->coef[d];
                    o[REC_STD + d] = k->std[d];
                    o[REC_EXCITED + d] = k->excited[d];
                    o[REC_CONVERGED + d] = k->converged[d];
                }
                o[REC_NIS] = k->nis;
                o[REC_SPRUNG_MASS_KG] = k->ms; o[REC_A_M] = k->a_m; o[REC_L_M] = k->l_m;
                o[REC_SIGMA_M_KG] = k->sig_m; o[REC_SIGMA_A_M] = k->sig_a; o[REC_SIGMA_L_M] = k->sig_l;
                for (int i = 0; i < 4; i++)
                    o[REC_NF_STD + i] = k->band_std[i];
                double mt = k->ttl[0];
                for (int i = 1; i < 4; i++)
                    if (k->ttl[i] < mt)
                        mt = k->ttl[i];
                o[REC_LTR] = k->ltr; o[REC_LTR_FRONT] = k->ltr_f; o[REC_LTR_REAR] = k->ltr_r;
                o[REC_MARGIN] = k->margin; o[REC_THRESHOLD_LOW_G] = k->thr_low; o[REC_MIN_TTL_S] = mt;
                o[REC_STEPS] = (double)k->steps; o[REC_OUTLIERS] = (double)k->outliers;
            }
        }
    }
    Py_END_ALLOW_THREADS
    report(k);
    ret = PyLong_FromLong(changes);
done:
    {
        Arg *all[] = {&aU, &aZ, &aA, &aD, &aY, &aT, &aRec, &aPred, &aNf, &aLv, &aTr, &aS};
        for (size_t i = 0; i < sizeof(all) / sizeof(all[0]); i++)
            if (all[i]->held)
                PyBuffer_Release(&all[i]->v);
    }
    return ret;
}

/* reset(): Pipeline.reset - estimator to the prior (counters kept), monitor reset, spread refreshed */
static PyObject *Kernel_reset(Kernel *k, PyObject *unused)
{
    est_reset(k);
    monitor_reset(k);
    k->k_pipe = 0;
    k->latched = 0;
    refresh_spread(k);
    report(k);
    Py_RETURN_NONE;
}

/* reset_estimator(): RegressionGpcEkf.reset() in compiled mode - the estimator to its prior
   (counters kept), its gate window closed, the spread refreshed */
static PyObject *Kernel_reset_estimator(Kernel *k, PyObject *unused)
{
    est_reset(k);
    refresh_spread(k);
    report(k);
    Py_RETURN_NONE;
}

/* state() -> the kernel's own state (what lives only in C), by the names Pipeline.state() gives
   for the numpy path too */
static PyObject *Kernel_state(Kernel *k, PyObject *unused)
{
    PyObject *gate = PyTuple_New(k->n);
    if (!gate)
        return NULL;
    for (int d = 0; d < k->n; d++)
        PyTuple_SET_ITEM(gate, d, PyFloat_FromDouble(k->gate[d]));
    return Py_BuildValue("{s:L,s:d,s:O,s:N,s:i,s:(dddd),s:(dddd),s:d,s:(dd),s:i,s:d,s:L,s:i}", "steps_since_start", k->k_est,
                         "jw", k->jw, "gates_open", k->gates_open ? Py_True : Py_False, "gate", gate,
                         "bound_flag", k->bound_flag, "strut_vel_mps", k->vel[0], k->vel[1], k->vel[2], k->vel[3],
                         "strut_acc_bias_mps2", k->vel_bias[0], k->vel_bias[1], k->vel_bias[2], k->vel_bias[3],
                         "yaw_acc", k->racc, "acc_cg", k->acc_cg[0], k->acc_cg[1], "level", k->level, "since_s", k->since, "pipeline_steps", k->k_pipe,
                         "latched", k->latched);
}

static PyMethodDef Kernel_methods[] = {
    {"step", (PyCFunction)(void (*)(void))Kernel_step, METH_FASTCALL,
     "step(u|None, z|None, azu|None, disp|None, dt, inputs_valid, yaw, frozen) -> the report tuple"},
    {"report", (PyCFunction)Kernel_report, METH_O, "report(level_changed) -> the report tuple, as step gives it"},
    {"run_rows", (PyCFunction)Kernel_run_rows, METH_VARARGS, "step many log rows (rt analyze)"},
    {"reset", (PyCFunction)Kernel_reset, METH_NOARGS, "Pipeline.reset()"},
    {"reset_estimator", (PyCFunction)Kernel_reset_estimator, METH_NOARGS, "RegressionGpcEkf.reset()"},
    {"state", (PyCFunction)Kernel_state, METH_NOARGS, "the kernel's own state (Pipeline.state())"},
    {NULL, NULL, 0, NULL}};

static PyTypeObject KernelType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "rt._kernel.Kernel",
    .tp_basicsize = sizeof(Kernel),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Compiled Pipeline step (see rt/kernel.py)",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Kernel_init,
    .tp_dealloc = (destructor)Kernel_dealloc,
    .tp_methods = Kernel_methods,
};

static struct PyModuleDef kernel_module = {PyModuleDef_HEAD_INIT, "rt._kernel",
                                           "Compiled per-sample Pipeline step", -1, NULL};

PyMODINIT_FUNC PyInit__kernel(void)
{
    if (PyType_Ready(&KernelType) < 0)
        return NULL;
    PyObject *mod = PyModule_Create(&kernel_module);
    if (!mod)
        return NULL;
    Py_INCREF(&KernelType);
    if (PyModule_AddObject(mod, "Kernel", (PyObject *)&KernelType) < 0) {
        Py_DECREF(&KernelType);
        Py_DECREF(mod);
        return NULL;
    }
    PyModule_AddIntConstant(mod, "SC_N", SC_N);
    PyModule_AddIntConstant(mod, "REC_N", REC_N);
    PyModule_AddStringConstant(mod, "SC_NAMES", SC_NAMES);
    PyModule_AddStringConstant(mod, "REC_NAMES", REC_NAMES);
    PyModule_AddIntConstant(mod, "ABI", 1);
#ifndef RT_KERNEL_SRC_SHA
#define RT_KERNEL_SRC_SHA ""
#endif
    PyModule_AddStringConstant(mod, "SOURCE_SHA", RT_KERNEL_SRC_SHA);
    return mod;
}
