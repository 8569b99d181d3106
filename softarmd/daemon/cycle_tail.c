/* What a control cycle computes after its setpoints went out (softarmd/daemon/cycle_tail.py):
 * the measured and desired tip in the world frame for the record and the telemetry, and the
 * worst chamber's distance between measured and commanded pressure. One foreign call instead
 * of a dozen interpreter-level array operations. Written for this project.
 */
#include <math.h>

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

enum { TIP = 1, RUNNING = 2, TRACKING = 4 };

/* The worst |measured - commanded| with TRACKING (NaN if any measured is NaN, as numpy's max
 * says), else 0. */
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
