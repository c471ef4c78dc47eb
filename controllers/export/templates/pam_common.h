/* pam-envs: what every exported controller shares (controllers.export): included once, by pam_controller.c.
 *
 * The finiteness checks, the estimator, the observation check against the env's range and, for the QP
 * controllers, DAQP's set-up and solve of a QP whose vectors are affine in a parameter. Compile without
 * -ffast-math: it removes the checks that keep NaN away from the actuator. */
#ifndef PAM_COMMON_H
#define PAM_COMMON_H
#include <math.h>
#include <string.h>
#include "pam_controller.h"

#define PAM_INF ((pam_real)INFINITY)

#if PAM_DAQP
/* One QP's data (pam_data.h): min 0.5 z'Hz + f'z s.t. lower <= [z; A z] <= upper, with f, lower and upper
   affine in the parameter, f = f0 + fmap p, ...; DAQP set up at the parameter `setup`. */
typedef struct {
    const pam_real *h, *a, *f0, *fmap, *l0, *lmap, *u0, *umap, *setup;
    const int *sense;
    c_float *h_work, *a_work; /* H and A in DAQP's precision, which DAQP's workspace points into */
    int n, m;
    void (*settings)(DAQPSettings *settings);
} pam_qp_data;

/* A QP member of pam_state, as the functions below take it. */
#define PAM_VIEW(member) \
    { &(member).work, &(member).settings, &(member).qp, (member).f, (member).bupper, (member).blower, (member).x, \
      (member).lam, (member).sense }
typedef struct {
    DAQPWorkspace *work;
    DAQPSettings *settings;
    DAQPProblem *qp;
    c_float *f, *bupper, *blower, *x, *lam;
    int *sense;
} pam_qp_view;
#endif

#include "pam_data.h"

/* Whether every entry is finite: no NaN or inf reaches the estimator, the QP or the actuator. */
static int pam_finite(const pam_real *v, int n) {
    for (int i = 0; i < n; i++)
        if (!isfinite(v[i])) return 0;
    return 1;
}

/* Clip an action into [-1, 1], write it and remember it: the answer to an invalid observation without a plan. */
static void emit(pam_state *s, const pam_real *a, pam_real action[PAM_N_U]) {
    for (int i = 0; i < PAM_N_U; i++) {
        action[i] = a[i] < -1 ? -1 : a[i] > 1 ? 1 : a[i];
        s->last[i] = action[i];
    }
    s->has_last = 1;
}

#if PAM_OBSERVER
/* The env's observation -> what the law acts on, [x_hat, u_prev, r, d_hat], with the estimator's Kalman step.
 *
 * As controllers.estimation.StateObserver: an episode's first estimate is the measured state with no
 * disturbance (on an outputs-only observation, the equilibrium that shows the measured outputs,
 * x = x_op + Nx (y - y_op)); each later one predicts with the nominal model and the applied input,
 * x+ = x_op + Ad (x - x_op) + Bd (u - u_op) + G d, d+ = d, and corrects with the steady-state gain,
 * [x; d] += L (y - C [x; d]), where y = C_m x_measured on a state observation and the observed outputs
 * themselves on an outputs-only one. Only a finite estimate is kept: one that overflowed on absurd values
 * leaves the last (the caller sees it in inner). */
static void observe(pam_state *s, const pam_real *obs, pam_real *inner) {
    const pam_real *meas = obs + PAM_MEASURED_AT, *u = obs + PAM_U_PREV_AT;
    pam_real e[PAM_NX + PAM_ND];
    if (!s->has_estimate) {
#if PAM_OBSERVER == 2
        for (int i = 0; i < PAM_NX; i++) {
            pam_real v = EST_X_OP[i];
            for (int j = 0; j < PAM_NY; j++) v += EST_NX[i * PAM_NY + j] * (meas[j] - EST_Y_OP[j]);
            e[i] = v;
        }
#else
        for (int i = 0; i < PAM_NX; i++) e[i] = meas[i];
#endif
        for (int i = 0; i < PAM_ND; i++) e[PAM_NX + i] = 0;
    } else {
        const pam_real *last = s->estimate;
        pam_real prior[PAM_NX + PAM_ND], y[PAM_NM];
        for (int i = 0; i < PAM_NX; i++) {
            pam_real v = EST_X_OP[i];
            for (int j = 0; j < PAM_NX; j++) v += EST_AD[i * PAM_NX + j] * (last[j] - EST_X_OP[j]);
            for (int j = 0; j < PAM_N_U; j++) v += EST_BD[i * PAM_N_U + j] * (u[j] - EST_U_OP[j]);
            for (int j = 0; j < PAM_ND; j++) v += EST_G[i * PAM_ND + j] * last[PAM_NX + j];
            prior[i] = v;
        }
        for (int i = 0; i < PAM_ND; i++) prior[PAM_NX + i] = last[PAM_NX + i];
        for (int i = 0; i < PAM_NM; i++) {
#if PAM_OBSERVER == 2
            pam_real v = meas[i];
#else
            pam_real v = 0;
            for (int j = 0; j < PAM_NX; j++) v += EST_CM[i * PAM_NX + j] * meas[j];
#endif
            for (int j = 0; j < PAM_NX + PAM_ND; j++) v -= EST_C[i * (PAM_NX + PAM_ND) + j] * prior[j];
            y[i] = v; /* the innovation */
        }
        for (int i = 0; i < PAM_NX + PAM_ND; i++) {
            pam_real v = prior[i];
            for (int j = 0; j < PAM_NM; j++) v += EST_L[i * PAM_NM + j] * y[j];
            e[i] = v;
        }
    }
    if (pam_finite(e, PAM_NX + PAM_ND)) {
        for (int i = 0; i < PAM_NX + PAM_ND; i++) s->estimate[i] = e[i];
        s->has_estimate = 1;
    }
    for (int i = 0; i < PAM_NX; i++) inner[PAM_INNER_STATE_AT + i] = e[i];
    for (int i = 0; i < PAM_N_U; i++) inner[PAM_INNER_U_AT + i] = u[i];
    for (int i = 0; i < PAM_REFERENCE_WIDTH; i++) inner[PAM_INNER_REFERENCE_AT + i] = obs[PAM_REFERENCE_AT + i];
    for (int i = 0; i < PAM_ND; i++) inner[PAM_INNER_D_AT + i] = e[PAM_NX + i];
}
#else
/* No estimator: the law acts on the observation itself. */
static void observe(pam_state *s, const pam_real *obs, pam_real *inner) {
    (void)s;
    for (int j = 0; j < PAM_N_INNER; j++) inner[j] = obs[j];
}
#endif

int pam_trusted(const pam_real obs[PAM_N_OBS]) {
    for (int i = 0; i < PAM_N_OBS; i++) {
        if (!isfinite(obs[i]) || obs[i] < OBS_LOW[i] || obs[i] > OBS_HIGH[i]) return 0;
    }
    return 1;
}

/* The observation the law acts on; 0 when it is not trusted, or when what observe() made of it is not finite. */
static int observe_trusted(pam_state *s, const pam_real *obs, pam_real *inner) {
    if (!pam_trusted(obs)) return 0;
    observe(s, obs, inner);
    return pam_finite(inner, PAM_N_INNER);
}

#if PAM_DAQP
#ifdef PAM_STATIC_ARENA
/* No heap: DAQP's set-up allocates from this arena once (pam_init), and frees nothing. */
#ifndef PAM_ARENA_BYTES
#define PAM_ARENA_BYTES 8192
#endif
static unsigned char pam_arena[PAM_ARENA_BYTES];
static size_t pam_arena_used;
void *pam_arena_malloc(size_t bytes) {
    size_t start = (pam_arena_used + 7u) & ~(size_t)7u;
    if (start + bytes > PAM_ARENA_BYTES) return NULL;
    pam_arena_used = start + bytes;
    return pam_arena + start;
}
void *pam_arena_calloc(size_t count, size_t size) {
    void *p = pam_arena_malloc(count * size);
    if (p != NULL) memset(p, 0, count * size);
    return p;
}
void pam_arena_free(void *p) { (void)p; }
unsigned long pam_arena_bytes_used(void) { return (unsigned long)pam_arena_used; }
#endif

/* The QP's vectors at a parameter: f = f0 + fmap p, lower = l0 + lmap p, upper = u0 + umap p. */
static void qp_vectors(const pam_qp_data *d, const pam_qp_view *v, const pam_real *p) {
    for (int i = 0; i < d->n; i++) {
        pam_real f = d->f0[i];
        for (int j = 0; j < PAM_N_PARAM; j++) f += d->fmap[i * PAM_N_PARAM + j] * p[j];
        v->f[i] = (c_float)f;
    }
    for (int i = 0; i < d->m; i++) {
        pam_real lo = d->l0[i], hi = d->u0[i];
        for (int j = 0; j < PAM_N_PARAM; j++) {
            lo += d->lmap[i * PAM_N_PARAM + j] * p[j];
            hi += d->umap[i * PAM_N_PARAM + j] * p[j];
        }
        v->blower[i] = (c_float)lo;
        v->bupper[i] = (c_float)hi;
    }
}

/* DAQP's set-up of one QP, at its setup parameter, with the Python policy's settings. */
static int setup_qp(const pam_qp_data *d, const pam_qp_view *v) {
    d->settings(v->settings);
    v->work->settings = v->settings;
    for (int i = 0; i < d->m; i++) v->sense[i] = d->sense[i];
    for (int i = 0; i < d->n * d->n; i++) d->h_work[i] = (c_float)d->h[i];
    for (int i = 0; i < (d->m - d->n) * d->n; i++) d->a_work[i] = (c_float)d->a[i];
    qp_vectors(d, v, d->setup);
    DAQPProblem qp = {d->n, d->m, d->n, d->h_work, v->f, d->a_work, v->bupper, v->blower, v->sense, NULL, 0, 0};
    *v->qp = qp;
    return setup_daqp_main(v->qp, v->work, NULL, 0);
}

/* The QP at parameter p: DAQP's update of its LDP and a warm-started solve. Returns DAQP's exit flag, or 0 for an
   answer that is not finite (finite data so large that the arithmetic overflowed: no answer). */
static int solve_qp(const pam_qp_data *d, const pam_qp_view *v, const pam_real *p, int *iterations) {
    qp_vectors(d, v, p);
    v->qp->f = v->f;
    v->qp->bupper = v->bupper;
    v->qp->blower = v->blower;
    int flag = daqp_update_ldp(DAQP_UPDATE_v | DAQP_UPDATE_d, v->work, v->qp);
    if (flag < 0) {
        *iterations = 0;
        return flag;
    }
    DAQPResult res;
    memset(&res, 0, sizeof(res));
    res.x = v->x;
    res.lam = v->lam;
    daqp_solve(&res, v->work);
    *iterations = res.iter;
    if (res.exitflag > 0 && !pam_finite(v->x, d->n)) return 0;
    return res.exitflag;
}

/* What pam_init allocated for one QP (the settings live in the state: DAQP must not free them). */
static void free_qp(const pam_qp_view *v) {
#ifndef PAM_STATIC_ARENA
    v->work->settings = NULL;
    free_daqp_workspace(v->work);
    free_daqp_ldp(v->work);
#else
    (void)v;
#endif
}

int pam_init(pam_state *s) {
    memset(s, 0, sizeof(*s));
    const pam_qp_view hard = PAM_VIEW(s->hard);
    int flag = setup_qp(&HARD, &hard);
#if PAM_HAS_SOFT
    const pam_qp_view soft = PAM_VIEW(s->soft);
    if (flag >= 0) flag = setup_qp(&SOFT, &soft);
#endif
    s->initialized = flag >= 0;
    return flag < 0 ? flag : 0;
}

void pam_free(pam_state *s) {
    const pam_qp_view hard = PAM_VIEW(s->hard);
    free_qp(&hard);
#if PAM_HAS_SOFT
    const pam_qp_view soft = PAM_VIEW(s->soft);
    free_qp(&soft);
#endif
    s->initialized = 0;
}

int pam_iterations(const pam_state *s) { return s->iterations; }

void pam_reset(pam_state *s) {
    s->has_plan = 0;
    s->has_last = 0;
#if PAM_OBSERVER
    s->has_estimate = 0;
#endif
}
#else
int pam_init(pam_state *s) {
    memset(s, 0, sizeof(*s));
    s->initialized = 1;
    return 0;
}

void pam_free(pam_state *s) { s->initialized = 0; }

int pam_iterations(const pam_state *s) {
    (void)s;
    return 0;
}

void pam_reset(pam_state *s) {
    s->has_last = 0;
#if PAM_OBSERVER
    s->has_estimate = 0;
#endif
}
#endif

unsigned long pam_state_size(void) { return sizeof(pam_state); }
#endif
