/* A control cycle's compiled part, between reading its inputs and writing its setpoints
 * (softarmd/daemon/cycle_step.py): the estimator's evaluation, the trajectory's row at the
 * cycle's time, the control law with its commit, the pressures it commands, the measured and
 * desired tip in the world frame and the worst chamber's pressure-tracking error. One foreign
 * call a cycle instead of four, with the interpreter-level steps between them. The compiled
 * CasADi calls run through softarm_inplace_call (softarmd/model/inplace_call.c), passed in as
 * a pointer. Written for this project.
 */
#include <math.h>
#include <string.h>

typedef int (*softarm_call_fn)(void *call);

typedef struct {
  const double *tip_body; /* the mocap's tip body position, world (3) */
  double *x_w;            /* out: measured tip, world (3) */
  const double *ref;      /* the reference sampled this cycle: x_d first, base frame */
  const double *R_wb;     /* base -> world rotation, row-major (9) */
  const double *p_wb;     /* base origin in the world (3) */
  double *xd_w;           /* out: desired tip, world (3); NaN when not running */
  const double *measured; /* measured chamber pressures [bar] (n) */
  const double *commanded;
  long long n;
} softarm_tail;

typedef struct {
  softarm_call_fn call; /* softarm_inplace_call */
  void *estimator;      /* its softarm_call: evaluated with ESTIMATE */
  void *law;            /* the selected law's softarm_call: evaluated with LAW */
  const double *table;  /* the running trajectory: rows x 9, row-major */
  long long rows;
  double dt;
  double *ref;          /* out: the table's row at t (9) */
  const double *p_law;  /* the law's pressures (tail.n) */
  double *worst;        /* out (1): see softarm_cycle_tail */
  softarm_tail tail;    /* tail.commanded: out, the law's pressures once committed */
} softarm_cycle;

enum { TIP = 1, RUNNING = 2, TRACKING = 4, ESTIMATE = 8, LAW = 16 };
enum { COMMITTED = 1, LAW_FAILED = 2, ESTIMATOR_FAILED = 4 };

/* The worst |measured - commanded| with TRACKING (NaN if any measured is NaN, as numpy's max
 * says), else 0; with TIP, x_w and xd_w (xd_w NaN unless RUNNING). */
double softarm_cycle_tail(const softarm_tail *t, int flags) {
  if (flags & TIP) {
    for (int i = 0; i < 3; i++) t->x_w[i] = t->tip_body[i];
    for (int i = 0; i < 3; i++) {
      const double *r = t->R_wb + 3 * i;
      t->xd_w[i] = (flags & RUNNING)
                       ? r[0] * t->ref[0] + r[1] * t->ref[1] + r[2] * t->ref[2] + t->p_wb[i]
                       : NAN;
    }
  }
  double worst = 0.0;
  if (flags & TRACKING) {
    for (long long i = 0; i < t->n; i++) {
      double d = fabs(t->measured[i] - t->commanded[i]);
      if (isnan(d)) return NAN;
      if (d > worst) worst = d;
    }
  }
  return worst;
}

/* Row of time t: round to the nearest sample, held at both ends (Trajectory.index). */
static long long row_at(double t, double dt, long long rows) {
  double x = t / dt + 0.5;
  if (!(x >= 1.0)) return 0; /* also NaN */
  if (x >= (double)rows) return rows - 1;
  return (long long)x;
}

/* ESTIMATE: evaluate the estimator. LAW: sample the trajectory at t, evaluate the law, and
 * copy its pressures to the commanded ones when the step committed (valid, finite): only
 * then is the cycle tracking (TRACKING is set by this call, not the caller). Then the tail
 * with TIP/RUNNING. Returns COMMITTED, LAW_FAILED, ESTIMATOR_FAILED bits. */
int softarm_cycle_step(softarm_cycle *c, int flags, double t) {
  int rc = 0;
  flags &= ~TRACKING;
  if ((flags & ESTIMATE) && c->call(c->estimator) < 0) rc |= ESTIMATOR_FAILED;
  if (flags & LAW) {
    memcpy(c->ref, c->table + 9 * row_at(t, c->dt, c->rows), 9 * sizeof(double));
    int r = c->call(c->law);
    if (r == 1) {
      memcpy((double *)c->tail.commanded, c->p_law, (size_t)c->tail.n * sizeof(double));
      rc |= COMMITTED;
      flags |= TRACKING;
    } else if (r < 0) {
      rc |= LAW_FAILED;
    }
  }
  c->worst[0] = softarm_cycle_tail(&c->tail, flags);
  return rc;
}
