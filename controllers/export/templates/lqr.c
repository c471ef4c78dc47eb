/* pam-envs: LQR tracking by steady-state target as an affine law of the observation (controllers.export).
 * action = offset + gain inner, clipped to [-1, 1], where inner is the observation, or the estimator's. */
#include "pam_common.h"

/* No observation to act on: the last action held, or the operating point's before the first. */
static int answer_invalid(pam_state *s, pam_real action[PAM_N_U]) {
    emit(s, s->has_last ? s->last : ACTION_OP, action);
    return PAM_INVALID_OBSERVATION;
}

int pam_step(pam_state *s, const pam_real obs[PAM_N_OBS], pam_real action[PAM_N_U]) {
    pam_real inner[PAM_N_INNER], a[PAM_N_U];
    if (!observe_trusted(s, obs, inner)) return answer_invalid(s, action);
    for (int i = 0; i < PAM_N_U; i++) {
        a[i] = LQR_OFFSET[i];
        for (int j = 0; j < PAM_N_INNER; j++) a[i] += LQR_GAIN[i * PAM_N_INNER + j] * inner[j];
    }
    if (!pam_finite(a, PAM_N_U)) return answer_invalid(s, action);
    emit(s, a, action);
    return PAM_SOLVED;
}
