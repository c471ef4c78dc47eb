/* pam-envs: the predictive safety filter (controllers.export from SafetyFilter).
 * min |v_0 - v_policy|^2 + ... over the moves, under the model, the bounds and the held-input terminal set
 * (build_filter_qp), solved by DAQP; vectors affine in theta = [x - x_op, u_prev - u_op, v_policy, d]. */
#include "pam_common.h"

int pam_intervened(const pam_state *s) { return s->intervened; }

/* No observation to act on: the plan's next move, past its end its last move held, else the last action, else the
   operating point's. Counted as an intervention. */
static int answer_invalid(pam_state *s, pam_real action[PAM_N_U]) {
    const pam_real *a = ACTION_OP;
    s->iterations = 0;
    if (s->has_plan) {
        if (s->plan_age + 1 < PAM_MOVES) s->plan_age += 1;
        a = s->plan + s->plan_age * PAM_N_U;
    } else if (s->has_last) {
        a = s->last;
    }
    pam_real held[PAM_N_U];
    for (int i = 0; i < PAM_N_U; i++) held[i] = a[i];
    emit(s, held, action);
    s->intervened = 1;
    return PAM_INVALID_OBSERVATION;
}

int pam_filter(pam_state *s, const pam_real obs[PAM_N_OBS], const pam_real proposal[PAM_N_U], pam_real action[PAM_N_U]) {
    pam_real inner[PAM_N_INNER], theta[PAM_N_PARAM], proposed[PAM_N_U], chosen[PAM_N_U];
    int its = 0, answer = PAM_SOLVED, valid = pam_finite(proposal, PAM_N_U);
    if (!observe_trusted(s, obs, inner)) return answer_invalid(s, action);
    for (int i = 0; i < PAM_N_U; i++) {
        /* A proposal that is not finite: the stand-in (the plan's next move, the last action or the applied input). */
        int next = s->plan_age + 1 < PAM_MOVES ? s->plan_age + 1 : PAM_MOVES - 1;
        pam_real p = valid        ? proposal[i]
                     : s->has_plan ? s->plan[next * PAM_N_U + i]
                     : s->has_last ? s->last[i]
                                   : (inner[PAM_INNER_U_AT + i] - U_LOW[i]) / U_HALF[i] - 1;
        proposed[i] = p < -1 ? -1 : p > 1 ? 1 : p;
    }
    for (int i = 0; i < PAM_NX; i++) theta[i] = inner[PAM_INNER_STATE_AT + i] - X_OP[i];
    for (int i = 0; i < PAM_N_U; i++) {
        theta[PAM_NX + i] = inner[PAM_INNER_U_AT + i] - U_OP[i];
        theta[PAM_NX + PAM_N_U + i] = proposed[i] - ACTION_OP[i];
    }
    for (int i = 0; i < PAM_ND; i++) theta[PAM_NX + 2 * PAM_N_U + i] = inner[PAM_INNER_D_AT + i];
    if (!pam_finite(theta, PAM_N_PARAM)) return answer_invalid(s, action);
    const pam_qp_view hard = PAM_VIEW(s->hard), soft = PAM_VIEW(s->soft);
    int status = solve_qp(&HARD, &hard, theta, &its);
    s->iterations = its;
    const c_float *solution = s->hard.x;
    if (status <= 0) {
        status = solve_qp(&SOFT, &soft, theta, &its);
        s->iterations += its;
        solution = s->soft.x;
        answer = PAM_SOFT;
    }
    if (status > 0) {
        for (int k = 0; k < PAM_PLAN; k++) s->plan[k] = (pam_real)solution[k] + ACTION_OP[k % PAM_N_U];
        s->has_plan = 1;
        s->plan_age = 0;
        for (int i = 0; i < PAM_N_U; i++) chosen[i] = s->plan[i];
    } else if (s->has_plan && s->plan_age + 1 < PAM_MOVES) {
        s->plan_age += 1;
        for (int i = 0; i < PAM_N_U; i++) chosen[i] = s->plan[s->plan_age * PAM_N_U + i];
        answer = PAM_SHIFTED;
    } else {
        for (int i = 0; i < PAM_N_U; i++) chosen[i] = proposed[i];
        answer = PAM_POLICY;
    }
    pam_real change = 0;
    for (int i = 0; i < PAM_N_U; i++) {
        pam_real d = chosen[i] > proposed[i] ? chosen[i] - proposed[i] : proposed[i] - chosen[i];
        if (d > change) change = d;
    }
    s->intervened = change > PAM_TOLERANCE || !valid;
    emit(s, s->intervened ? chosen : proposed, action);
    return valid ? answer : PAM_INVALID_PROPOSAL;
}
