/* pam-envs: linear MPC (controllers.export from MPCPolicy).
 * The QP min 0.5 z'Hz + f'z s.t. lower <= [z; A z] <= upper, with f, lower and upper affine in the
 * observation the law acts on (MPCPolicy's observation QP), solved by DAQP with the Python policy's settings;
 * a failed solve falls back to the soft retry, the last plan's next move, then saturated LQR, as in Python. */
#include "pam_common.h"

/* The last plan's next move: shift it by one move, its last move held. */
static void shift_plan(pam_state *s) {
    for (int k = 0; k < PAM_PLAN - PAM_N_U; k++) s->plan[k] = s->plan[k + PAM_N_U];
    s->plan_age += 1;
}

/* No observation to act on: the last plan's next move, else the last action held, else the operating point's. */
static int answer_invalid(pam_state *s, pam_real action[PAM_N_U]) {
    pam_real a[PAM_N_U];
    s->iterations = 0;
    if (s->has_plan && s->plan_age + 1 < PAM_MOVES) {
        shift_plan(s);
        for (int i = 0; i < PAM_N_U; i++) a[i] = ACTION_OP[i] + s->plan[i];
    } else {
        for (int i = 0; i < PAM_N_U; i++) a[i] = s->has_last ? s->last[i] : (pam_real)ACTION_OP[i];
    }
    emit(s, a, action);
    return PAM_INVALID_OBSERVATION;
}

/* A QP's answer as the new plan (its moves from the variable input_at on). */
static void take_plan(pam_state *s, const c_float *x, int input_at) {
    for (int k = 0; k < PAM_PLAN; k++) s->plan[k] = (pam_real)x[input_at + k];
    s->has_plan = 1;
    s->plan_age = 0;
}

int pam_step(pam_state *s, const pam_real obs[PAM_N_OBS], pam_real action[PAM_N_U]) {
    int its = 0, answer = -1;
    pam_real inner[PAM_N_INNER], a[PAM_N_U];
    if (!observe_trusted(s, obs, inner)) return answer_invalid(s, action);
    const pam_qp_view hard = PAM_VIEW(s->hard);
    int status = solve_qp(&HARD, &hard, inner, &its);
    s->iterations = its;
    if (status > 0) {
        take_plan(s, s->hard.x, PAM_HARD_INPUT_AT);
        answer = PAM_SOLVED;
    } else {
#if PAM_HAS_SOFT
        const pam_qp_view soft = PAM_VIEW(s->soft);
        status = solve_qp(&SOFT, &soft, inner, &its);
        s->iterations += its;
        if (status > 0) {
            take_plan(s, s->soft.x, PAM_SOFT_INPUT_AT);
            answer = PAM_SOFT;
        }
#endif
        if (answer < 0 && s->has_plan && s->plan_age + 1 < PAM_MOVES) {
            shift_plan(s);
            answer = PAM_SHIFTED;
        }
        if (answer < 0) {
            s->has_plan = 0;
            for (int i = 0; i < PAM_N_U; i++) {
                a[i] = LQR_OFFSET[i];
                for (int j = 0; j < PAM_N_INNER; j++) a[i] += LQR_GAIN[i * PAM_N_INNER + j] * inner[j];
            }
            if (!pam_finite(a, PAM_N_U)) return answer_invalid(s, action);
            emit(s, a, action);
            return PAM_LQR;
        }
    }
    for (int i = 0; i < PAM_N_U; i++) a[i] = ACTION_OP[i] + s->plan[i];
    emit(s, a, action);
    return answer;
}
