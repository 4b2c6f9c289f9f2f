/* The damped least-squares IK loop of lgpforce.ik, compiled.

   The same algorithm as lgpforce.ik._dls_python (its Python form, with Pinocchio), on a
   serial chain of 1-DoF revolute and prismatic joints described by the Pinocchio model's
   joint placements and axes (lgpforce.kinematics._parse_joints): per iteration the frame's
   forward kinematics, the Jacobian of the point `offset` in it (world axes), the error
   (position; orientation by Pinocchio's log3, or the z axis alone), a damped step
   J^T (J J^T + d I)^-1 e clamped to +-step_max, then the joint limits. The Python loop spends
   about 50 us an iteration in interpreter overhead; this one about 3 us, the call included. tests/test_ik.py
   holds it to the Python loop and its kinematics to Pinocchio's.

   Arrays are row-major; a placement is 12 doubles: the rotation's 9 entries, then the
   translation. */

#include <math.h>
#include <float.h>
#include <string.h>

#define MAX_JOINTS 64

typedef struct {
    double R[9];
    double p[3];
} Pose;

static void matmul3(const double *A, const double *B, double *C) {
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            C[3 * i + j] = A[3 * i] * B[j] + A[3 * i + 1] * B[3 + j] + A[3 * i + 2] * B[6 + j];
}

static void matvec3(const double *A, const double *x, double *y) {
    for (int i = 0; i < 3; i++)
        y[i] = A[3 * i] * x[0] + A[3 * i + 1] * x[1] + A[3 * i + 2] * x[2];
}

static void cross(const double *a, const double *b, double *c) {
    c[0] = a[1] * b[2] - a[2] * b[1];
    c[1] = a[2] * b[0] - a[0] * b[2];
    c[2] = a[0] * b[1] - a[1] * b[0];
}

/* Rotation by q about a unit axis (aligned: 0/1/2 for x/y/z, written exactly; -1: any). */
static void axis_rotation(const double *a, int aligned, double q, double *R) {
    double c = cos(q), s = sin(q);
    if (aligned >= 0) {
        int i = aligned, j = (aligned + 1) % 3, k = (aligned + 2) % 3;
        memset(R, 0, 9 * sizeof(double));
        R[3 * i + i] = 1.0;
        R[3 * j + j] = c;
        R[3 * k + k] = c;
        R[3 * k + j] = s;
        R[3 * j + k] = -s;
        return;
    }
    double t = 1.0 - c;
    R[0] = c + t * a[0] * a[0];
    R[1] = t * a[0] * a[1] - s * a[2];
    R[2] = t * a[0] * a[2] + s * a[1];
    R[3] = t * a[0] * a[1] + s * a[2];
    R[4] = c + t * a[1] * a[1];
    R[5] = t * a[1] * a[2] - s * a[0];
    R[6] = t * a[0] * a[2] - s * a[1];
    R[7] = t * a[1] * a[2] + s * a[0];
    R[8] = c + t * a[2] * a[2];
}

/* One axis of Pinocchio's log3 near pi (internal::compute_theta_axis). */
static void theta_axis(int i0, double val, const double *R, double *angle, double *axis) {
    const double eps = DBL_EPSILON;
    int i1 = (i0 + 1) % 3, i2 = (i0 + 2) % 3;
    double s = sqrt(val + eps + eps * eps) * (R[3 * i2 + i1] >= R[3 * i1 + i2] ? 1.0 : -1.0);
    axis[i0] = s / 2.0;
    axis[i1] = 1.0 / (2.0 * s) * (R[3 * i1 + i0] + R[3 * i0 + i1]);
    axis[i2] = 1.0 / (2.0 * s) * (R[3 * i2 + i0] + R[3 * i0 + i2]);
    double w = 1.0 / (2.0 * s) * (R[3 * i2 + i1] - R[3 * i1 + i2]);
    double n = sqrt(axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]);
    *angle = 2.0 * atan2(n, w);
    for (int k = 0; k < 3; k++) axis[k] /= n;
}

/* Pinocchio's log3 (spatial/log.hxx, log3_impl): the rotation vector of R (Pinocchio
   evaluates both branches and selects one; this evaluates the one it selects). */
static void log3(const double *Rin, double *out) {
    const double eps = DBL_EPSILON;
    /* TaylorSeriesExpansion<double>::precision<2>(): eps^(1/3) */
    static double prec = 0.0;
    if (prec == 0.0) prec = pow(DBL_EPSILON, 1.0 / 3.0);
    double c0[3], c1[3], c2[3], R[9];
    double n0 = sqrt(Rin[0] * Rin[0] + Rin[3] * Rin[3] + Rin[6] * Rin[6]);
    double n1 = sqrt(Rin[1] * Rin[1] + Rin[4] * Rin[4] + Rin[7] * Rin[7]);
    for (int i = 0; i < 3; i++) {
        c0[i] = Rin[3 * i] / n0;
        c1[i] = Rin[3 * i + 1] / n1;
    }
    cross(c0, c1, c2);
    cross(c1, c2, c0);
    for (int i = 0; i < 3; i++) {
        R[3 * i] = c0[i];
        R[3 * i + 1] = c1[i];
        R[3 * i + 2] = c2[i];
    }
    double tr = R[0] + R[4] + R[8];
    double cos_value = (tr - 1.0) / 2.0;
    if (!(cos_value >= -1.0 + prec)) { /* near pi: the axis of the largest diagonal entry */
        double val[3], axis[3], theta;
        for (int k = 0; k < 3; k++) val[k] = 2.0 * R[4 * k] - tr + 1.0;
        int pick = val[0] >= val[1] ? (val[0] >= val[2] ? 0 : 2) : (val[1] >= val[2] ? 1 : 2);
        theta_axis(pick, val[pick], R, &theta, axis);
        for (int k = 0; k < 3; k++) out[k] = theta * axis[k];
        return;
    }
    double acos_expansion = sqrt(2.0 * (1.0 - cos_value) + eps * eps);
    double theta = tr <= 3.0 - prec
                       ? (tr >= -1.0 + prec ? acos(cos_value) : M_PI - acos_expansion)
                       : acos_expansion;
    double a[3] = {0.5 * (R[7] - R[5]), 0.5 * (R[2] - R[6]), 0.5 * (R[3] - R[1])};
    double nsq = a[0] * a[0] + a[1] * a[1] + a[2] * a[2];
    double t = theta >= prec ? theta / sin(theta) : 1.0 + nsq / 6.0 + nsq * nsq * 3.0 / 40.0;
    for (int k = 0; k < 3; k++) out[k] = t * a[k];
}

/* log3 alone (tests). */
void lgp_log3(const double *R, double *out) { log3(R, out); }

/* Solve the 6x6 symmetric positive definite A y = b (Cholesky); 0 if A is not. */
static int spd_solve6(double *A, const double *b, double *y) {
    for (int j = 0; j < 6; j++) {
        double d = A[6 * j + j];
        for (int k = 0; k < j; k++) d -= A[6 * j + k] * A[6 * j + k];
        if (!(d > 0.0)) return 0;
        d = sqrt(d);
        A[6 * j + j] = d;
        for (int i = j + 1; i < 6; i++) {
            double v = A[6 * i + j];
            for (int k = 0; k < j; k++) v -= A[6 * i + k] * A[6 * j + k];
            A[6 * i + j] = v / d;
        }
    }
    for (int i = 0; i < 6; i++) {
        double v = b[i];
        for (int k = 0; k < i; k++) v -= A[6 * i + k] * y[k];
        y[i] = v / A[6 * i + i];
    }
    for (int i = 5; i >= 0; i--) {
        double v = y[i];
        for (int k = i + 1; k < 6; k++) v -= A[6 * k + i] * y[k];
        y[i] = v / A[6 * i + i];
    }
    return 1;
}

typedef struct {
    int nj, nq;
    const int *parent, *prismatic, *aligned, *idx_q;
    const double *axis, *place;
    int frame_joint;
    const double *frame_place;
} Chain;

/* The frame pose, the point `offset` in it and the point's 6 x nq Jacobian (world axes). */
static void kinematics(const Chain *c, const double *q, const double *offset, double *Rf,
                       double *point, double *J) {
    Pose w[MAX_JOINTS + 1];
    memset(w[0].R, 0, sizeof w[0].R);
    w[0].R[0] = w[0].R[4] = w[0].R[8] = 1.0;
    memset(w[0].p, 0, sizeof w[0].p);
    for (int j = 1; j <= c->nj; j++) {
        const Pose *up = &w[c->parent[j - 1]];
        const double *pl = c->place + 12 * (j - 1), *ax = c->axis + 3 * (j - 1);
        double Rp[9], t[3];
        matmul3(up->R, pl, Rp);
        matvec3(up->R, pl + 9, t);
        for (int k = 0; k < 3; k++) w[j].p[k] = up->p[k] + t[k];
        double qj = q[c->idx_q[j - 1]];
        if (c->prismatic[j - 1]) {
            memcpy(w[j].R, Rp, sizeof Rp);
            matvec3(Rp, ax, t);
            for (int k = 0; k < 3; k++) w[j].p[k] += t[k] * qj;
        } else {
            double Rq[9];
            axis_rotation(ax, c->aligned[j - 1], qj, Rq);
            matmul3(Rp, Rq, w[j].R);
        }
    }
    const Pose *fj = &w[c->frame_joint];
    double t[3];
    matmul3(fj->R, c->frame_place, Rf);
    matvec3(fj->R, c->frame_place + 9, t);
    double arm[3];
    matvec3(Rf, offset, arm);
    for (int k = 0; k < 3; k++) point[k] = fj->p[k] + t[k] + arm[k];
    memset(J, 0, 6 * c->nq * sizeof(double));
    for (int j = c->frame_joint; j > 0; j = c->parent[j - 1]) {
        double a[3], lin[3], r[3];
        int col = c->idx_q[j - 1];
        matvec3(w[j].R, c->axis + 3 * (j - 1), a);
        if (c->prismatic[j - 1]) {
            for (int k = 0; k < 3; k++) J[k * c->nq + col] = a[k];
        } else {
            for (int k = 0; k < 3; k++) r[k] = point[k] - w[j].p[k];
            cross(a, r, lin);
            for (int k = 0; k < 3; k++) {
                J[k * c->nq + col] = lin[k];
                J[(3 + k) * c->nq + col] = a[k];
            }
        }
    }
}

/* Forward kinematics only (tests): the frame's pose and the point's Jacobian at q. */
int lgp_ik_kinematics(int nj, int nq, const int *parent, const int *prismatic,
                      const int *aligned, const int *idx_q, const double *axis,
                      const double *place, int frame_joint, const double *frame_place,
                      const double *q, const double *offset, double *Rf, double *point,
                      double *J) {
    if (nj > MAX_JOINTS || nq > MAX_JOINTS) return -1;
    Chain c = {nj, nq, parent, prismatic, aligned, idx_q, axis, place, frame_joint,
               frame_place};
    kinematics(&c, q, offset, Rf, point, J);
    return 0;
}

/* lgpforce.ik.dls from the given starts (row-major, restarts x nq), each in turn until one
   converges: the best configuration in q_out, its last residual norm in *err_out and that
   residual (position, then orientation; axes of the chain's root) in e_out.
   step_max <= 0: steps unclamped. Returns -1 for a chain too long for this loop. */
int lgp_ik_solve(int nj, int nq, const int *parent, const int *prismatic, const int *aligned,
                 const int *idx_q, const double *axis, const double *place, int frame_joint,
                 const double *frame_place, const double *offset, const double *goal,
                 int axis_only, const double *lower, const double *upper,
                 const double *starts, int restarts, int iterations, double tol,
                 double damping, double step_max, double *q_out, double *err_out,
                 double *e_out) {
    if (nj > MAX_JOINTS || nq > MAX_JOINTS) return -1;
    Chain c = {nj, nq, parent, prismatic, aligned, idx_q, axis, place, frame_joint,
               frame_place};
    double q[MAX_JOINTS], J[6 * MAX_JOINTS], Rf[9], point[3], e[6], y[6], A[36];
    double best_err = INFINITY, best_e[6] = {INFINITY, INFINITY, INFINITY, INFINITY,
                                              INFINITY, INFINITY};
    const double *goal_R = goal, *goal_p = goal + 9;
    memcpy(q_out, starts, nq * sizeof(double));
    for (int attempt = 0; attempt < restarts; attempt++) {
        memcpy(q, starts + attempt * nq, nq * sizeof(double));
        double err = INFINITY;
        for (int k = 0; k < 6; k++) e[k] = INFINITY;
        for (int it = 0; it < iterations; it++) {
            kinematics(&c, q, offset, Rf, point, J);
            for (int k = 0; k < 3; k++) e[k] = goal_p[k] - point[k];
            if (axis_only) {
                double z[3] = {Rf[2], Rf[5], Rf[8]}, gz[3] = {goal_R[2], goal_R[5], goal_R[8]};
                cross(z, gz, e + 3);
            } else {
                double M[9], Rt[9], w[3];
                for (int i = 0; i < 3; i++)
                    for (int j = 0; j < 3; j++) Rt[3 * i + j] = Rf[3 * j + i];
                matmul3(Rt, goal_R, M);
                log3(M, w);
                matvec3(Rf, w, e + 3);
            }
            double ss = 0.0;
            for (int k = 0; k < 6; k++) ss += e[k] * e[k];
            err = sqrt(ss);
            if (err < tol) break;
            for (int i = 0; i < 6; i++)
                for (int j = 0; j <= i; j++) {
                    double v = 0.0;
                    for (int k = 0; k < nq; k++) v += J[i * nq + k] * J[j * nq + k];
                    A[6 * i + j] = A[6 * j + i] = v + (i == j ? damping : 0.0);
                }
            if (!spd_solve6(A, e, y)) {
                err = NAN;
                break;
            }
            for (int k = 0; k < nq; k++) {
                double s = 0.0;
                for (int i = 0; i < 6; i++) s += J[i * nq + k] * y[i];
                if (step_max > 0.0) s = s < -step_max ? -step_max : (s > step_max ? step_max : s);
                double v = q[k] + s;
                v = v < lower[k] ? lower[k] : v;
                q[k] = v > upper[k] ? upper[k] : v;
            }
        }
        if (err < best_err) {
            best_err = err;
            memcpy(best_e, e, sizeof best_e);
            memcpy(q_out, q, nq * sizeof(double));
        }
        if (best_err < tol) break;
    }
    *err_out = best_err;
    memcpy(e_out, best_e, sizeof best_e);
    return 0;
}
