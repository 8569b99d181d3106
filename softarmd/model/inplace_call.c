/* Evaluate one CasADi-generated function on bound buffers, then commit its new state.
 *
 * The real-time loop's compiled calls (the estimator, the control laws) each produce a next
 * state that becomes the state only if the step is valid. Doing the call, the validity test
 * and the copies here costs one foreign call a cycle instead of a dozen interpreter-level
 * array operations (softarmd/model/native.py). Written for this project; no generated code.
 */
#include <math.h>
#include <string.h>

typedef long long casadi_int; /* CasADi's generated code: #define casadi_int long long int */
typedef int (*casadi_fn)(const double **arg, double **res, casadi_int *iw, double *w, int mem);

enum { MAX_COPIES = 8 };

typedef struct {
  const double *src;
  double *dst;
  long long n;
} softarm_copy;

typedef struct {
  casadi_fn fn;
  const double **arg;
  double **res;
  casadi_int *iw;
  double *w;
  long long mem;
  const double *valid;  /* NULL: always valid; else valid iff *valid > 0.5 */
  const double *finite; /* these n_finite outputs must be finite too */
  long long n_finite;
  long long n_copies;
  softarm_copy copies[MAX_COPIES];
} softarm_call;

/* 1: evaluated and committed; 0: evaluated, not valid, nothing committed; -1: the function
 * itself failed (nothing committed). */
int softarm_inplace_call(softarm_call *c) {
  if (c->fn(c->arg, c->res, c->iw, c->w, (int)c->mem) != 0) return -1;
  if (c->valid != NULL && !(*c->valid > 0.5)) return 0; /* NaN compares false: not valid */
  for (long long i = 0; i < c->n_finite; i++)
    if (!isfinite(c->finite[i])) return 0;
  for (long long k = 0; k < c->n_copies; k++)
    memcpy(c->copies[k].dst, c->copies[k].src, (size_t)c->copies[k].n * sizeof(double));
  return 1;
}
