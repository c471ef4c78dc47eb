/* pam-envs: an exported controller's interface (controllers.export; its sizes and kind in pam_config.h). */
#ifndef PAM_CONTROLLER_H
#define PAM_CONTROLLER_H
#include "pam_config.h"
#if PAM_DAQP
#include "api.h"
#include "utils.h"
#endif

/* What pam_step (pam_filter) answered with. */
#define PAM_SOLVED 0
#define PAM_SOFT 1
#define PAM_SHIFTED 2
#define PAM_LQR 3
#define PAM_POLICY 4
/* The observation (or what the controller computed from it) was not finite, or outside the range the env
   produces: the last plan's next move, the last action or the operating point's action; the estimate was not
   updated. */
#define PAM_INVALID_OBSERVATION 5
/* A filter's proposal was not finite: the filter's stand-in (the plan's next move, the last action or the
   applied input) was made safe in its place. */
#define PAM_INVALID_PROPOSAL 6

#if PAM_DAQP
/* One QP's DAQP workspace, settings and problem, and the vectors a step writes. */
#define PAM_QP_MEMBER(N, M)                                                  \
    struct {                                                                 \
        DAQPWorkspace work;                                                  \
        DAQPSettings settings;                                               \
        DAQPProblem qp;                                                      \
        c_float f[N], bupper[M], blower[M], x[N], lam[M];                    \
        int sense[M];                                                        \
    }
#endif

typedef struct {
#if PAM_DAQP
    PAM_QP_MEMBER(PAM_HARD_N, PAM_HARD_M) hard;
#if PAM_HAS_SOFT
    PAM_QP_MEMBER(PAM_SOFT_N, PAM_SOFT_M) soft;
#endif
    pam_real plan[PAM_PLAN];
    int has_plan, plan_age, iterations;
#endif
#if PAM_IS_FILTER
    int intervened;
#endif
#if PAM_OBSERVER
    pam_real estimate[PAM_NX + PAM_ND];
    int has_estimate;
#endif
    pam_real last[PAM_N_U];
    int has_last;
    int initialized;
} pam_state;

/* Set a state up (once, before the first step): DAQP's workspaces. Returns 0, or < 0 if DAQP refused the QP. */
int pam_init(pam_state *s);
/* A new episode: forget the last plan, action and estimate (the solver's warm start stays, as in Python). */
void pam_reset(pam_state *s);
#if PAM_IS_FILTER
/* One step of the filter: the policy's proposed action (normalized) made safe; returns PAM_SOLVED (passed or
   changed: see pam_intervened), PAM_SOFT, PAM_SHIFTED, PAM_POLICY (no plan: the proposal itself),
   PAM_INVALID_OBSERVATION (the plan's next move, or its last held) or PAM_INVALID_PROPOSAL. */
int pam_filter(pam_state *s, const pam_real obs[PAM_N_OBS], const pam_real proposal[PAM_N_U], pam_real action[PAM_N_U]);
/* Whether the last pam_filter changed the proposal (by more than the tolerance, or it was not finite). */
int pam_intervened(const pam_state *s);
#else
/* One step: the normalized action in [-1, 1] (always finite) for an observation; returns PAM_SOLVED,
   PAM_SOFT, PAM_SHIFTED, PAM_LQR or PAM_INVALID_OBSERVATION. */
int pam_step(pam_state *s, const pam_real obs[PAM_N_OBS], pam_real action[PAM_N_U]);
#endif
/* Release what pam_init allocated (a no-op with PAM_STATIC_ARENA). */
void pam_free(pam_state *s);
/* Whether the step acts on an observation: every reading finite and inside the range the env produces (its
   observation space; u_prev inside the input range). Any other is a broken sensor's: PAM_INVALID_OBSERVATION. */
int pam_trusted(const pam_real obs[PAM_N_OBS]);
/* The iterations of the last step's QP solves. */
int pam_iterations(const pam_state *s);
/* sizeof(pam_state), for hosts that allocate the state themselves. */
unsigned long pam_state_size(void);
#endif
