/* The physics-rate loop of one MPC sample, for vtol_mj.sim.inner.CompiledSubsteps.

   CasADi's C of vtol_step_law (vtol_mj.model.dfl.DFL.step_fn: read the pose into xbar with the
   centre of mass and the yaw unwrapped, the regularity guard, the held DFL law, the thrust
   integrator, the allocation to the nu actuators) is prepended to this file, which adds only what runs around it: MuJoCo's step and the records.
   So are the #defines of the law's output layout and the loop's limits (vtol_mj.sim.inner.loop_defines,
   from the Python constants): VTOL_NXBAR (the size of xbar), VTOL_READ, VTOL_NEXT, VTOL_FLAGS,
   VTOL_CTRL (where the state read, the state next, the two flags and the nu controls start in the
   law's output) and VTOL_MAX_NU (the most actuators). */
#include <string.h>
#include <time.h>
#include <mujoco/mujoco.h>

static double now(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

static int warnings(const mjData* d) {
  int n = 0;
  for (int i = 0; i < mjNWARNING; i++) n += d->warning[i].number;
  return n;
}

/* n physics steps of the cascade. xbar (VTOL_NXBAR, in/out): the controller's extended state (thrust
   states and unwrapped yaw kept across calls). geom_kind: 1 vehicle, 2 obstacle, else 0.
   Returns the number of steps done (fewer than n if step j raised a MuJoCo warning: j, that step
   not recorded, since MuJoCo may have reset the state), or -(j + 1) if Abar is singular before
   step j (not taken; xbar then holds the state read, for the error message). mocap_in (n rows of
   nmocap * 3, or NULL when nmocap is 0): the moving obstacles' mocap_pos for each step, written before it. */
int vtol_substeps(const mjModel* m, mjData* d, int qa, int va, int nu, int n, double h, const double* v,
                  double* xbar, const unsigned char* geom_kind, double* w, long long* iw, double* t_out,
                  double* pose_out, double* qvel_out, double* ctrl_out, long long* contacts_out,
                  const double* mocap_in, int nmocap, double* law_time) {
  double out[VTOL_CTRL + VTOL_MAX_NU], hh = h;
  if (nu > VTOL_MAX_NU) return 0;
  const casadi_real* arg[5] = {d->qpos + qa, d->qvel + va, xbar, v, &hh};
  casadi_real* res[1] = {out};
  const int warned = warnings(d);
  for (int j = 0; j < n; j++) {
    double t0 = now();
    vtol_step_law(arg, res, iw, w, 0);
    if (!(out[VTOL_FLAGS] != 0.0 && out[VTOL_FLAGS + 1] != 0.0)) {
      memcpy(xbar, out + VTOL_READ, VTOL_NXBAR * sizeof(double));
      return -(j + 1);
    }
    memcpy(xbar, out + VTOL_NEXT, VTOL_NXBAR * sizeof(double));
    for (int i = 0; i < nu; i++) d->ctrl[i] = out[VTOL_CTRL + i];
    *law_time += now() - t0;
    for (int i = 0; i < nu; i++) ctrl_out[nu * j + i] = d->ctrl[i];
    if (nmocap > 0) memcpy(d->mocap_pos, mocap_in + 3 * nmocap * j, 3 * nmocap * sizeof(double));
    mj_step(m, d);
    if (warnings(d) != warned) return j;
    t_out[j] = d->time;
    for (int i = 0; i < 7; i++) pose_out[7 * j + i] = d->qpos[qa + i];
    for (int i = 0; i < 6; i++) qvel_out[6 * j + i] = d->qvel[va + i];
    long long c = 0;
    for (int i = 0; i < d->ncon; i++) {
      int g1 = d->contact[i].geom[0], g2 = d->contact[i].geom[1];
      if (g1 >= 0 && g2 >= 0 &&
          ((geom_kind[g1] == 1 && geom_kind[g2] == 2) || (geom_kind[g1] == 2 && geom_kind[g2] == 1))) c++;
    }
    contacts_out[j] = c;
  }
  return n;
}
