/* lgpforce's linear solver for Ipopt: the KKT systems of the keyframe programs, the
 * stability bound's closures and the path program, behind HSL MA27's four routines (Ipopt
 * loads them from this library with linear_solver=ma27 and hsllib=<its path>; nothing of
 * HSL is in here). lgpforce.linsolve compiles it once per machine.
 *
 * Ipopt's augmented system holds, beside the primal variables and the equalities'
 * multipliers, one slack and one multiplier per inequality. A slack's row has a single
 * off-diagonal entry (a leaf), coupled only to its multiplier's row. Those leaves and the
 * rows they hang on are eliminated first, each with a 1x1 pivot or a leaf with its row as
 * a 2x2 pivot, only where the pivot passes MA27's threshold test (no entry of its column of
 * L above 1/u, u = CNTL(1), Ipopt's ma27_pivtol); a row whose pivot fails joins the rest.
 * The rest (the primal variables, the equalities' multipliers, the failed rows: on these
 * programs fifteen to a few hundred rows) is equilibrated (each row and column
 * scaled by the root of its largest entry: a congruence, so the same inertia) and
 * factorised densely with LAPACK's Bunch-Kaufman dsytrf from the BLAS CasADi ships. The
 * inertia Ipopt asks for is counted from both parts' pivots; a dense pivot at most
 * NULL_PIVOT of the equilibrated rows is reported singular (MA27's IFLAG -5), so that Ipopt
 * regularises rather than trust the sign of rounding noise. */
#include <math.h>
#include <stdlib.h>
#include <string.h>

extern void dsytrf_(const char *uplo, const int *n, double *a, const int *lda, int *ipiv,
                    double *work, const int *lwork, int *info);
extern void dsytrs_(const char *uplo, const int *n, const int *nrhs, const double *a,
                    const int *lda, const int *ipiv, double *b, const int *ldb, int *info);

enum { DENSE = 0, SPARSE = 1 };
enum { PIV1 = 1, PIV2 = 2 };
enum { H_N, H_M, H_NPIV, H_NZ, HEADER };
#define LWORK_PER_ROW 32
/* a pivot of the equilibrated dense part at most this large is taken as zero: singular */
#define NULL_PIVOT 1e-14

/* The integer workspace IW:
 *   header | ptr (n+1) | idx (2 nz) | step (n) | order (2 n) | pos (n) | ipiv (n)
 *   | where (2 nz) | scratch (5 n + 2 nz + 1)
 * The real workspace A, after the nz matrix values Ipopt writes there:
 *   val (2 nz) | diag (n) | inv (3 n) | gather (n) | scale (n) | dense (m m)
 *   | work (32 (m+1)) */

static long int_need(int nz, int n) {
  return HEADER + (n + 1) + 2L * nz + n + 2L * n + n + n + 2L * nz + (5L * n + 2L * nz + 1);
}

static long real_need(int nz, int n, int m) {
  return (long)nz + 2L * nz + n + 3L * n + 2L * n + (long)m * m + (long)LWORK_PER_ROW * (m + 1);
}

struct layout {
  int *ptr, *idx, *step, *order, *pos, *ipiv, *where, *scratch;
  double *val, *diag, *inv, *gather, *scale, *dense, *work;
};

static struct layout lay_out(int n, int nz, int m, int *iw, double *a) {
  struct layout l;
  l.ptr = iw + HEADER;
  l.idx = l.ptr + n + 1;
  l.step = l.idx + 2 * (long)nz;
  l.order = l.step + n;
  l.pos = l.order + 2 * (long)n;
  l.ipiv = l.pos + n;
  l.where = l.ipiv + n;
  l.scratch = l.where + 2 * (long)nz;
  l.val = a + nz;
  l.diag = l.val + 2 * (long)nz;
  l.inv = l.diag + n;
  l.gather = l.inv + 3 * (long)n;
  l.scale = l.gather + n;
  l.dense = l.scale + n;
  l.work = l.dense + (long)m * m;
  return l;
}

void ma27id_(int *icntl, double *cntl) {
  for (int i = 0; i < 30; ++i) icntl[i] = 0;
  for (int i = 0; i < 5; ++i) cntl[i] = 0.0;
  cntl[0] = 1e-8;
}

/* The symmetric pattern (both triangles, repeats merged, no diagonal) as rows ptr/idx,
 * and where[2k], where[2k+1] the slots of triplet k in its two rows (-1: a diagonal
 * entry). scratch holds 3 n + 1 + 2 nz integers. */
static void pattern(int n, int nz, const int *irn, const int *icn, int *ptr, int *idx,
                    int *where, int *scratch) {
  int *len = scratch, *mark = len + n, *start = mark + n, *raw = start + n + 1;
  for (int i = 0; i <= n; ++i) ptr[i] = 0;
  for (int k = 0; k < nz; ++k) {
    int i = irn[k] - 1, j = icn[k] - 1;
    if (i != j) { ptr[i + 1]++; ptr[j + 1]++; }
  }
  for (int i = 0; i < n; ++i) ptr[i + 1] += ptr[i];
  for (int i = 0; i < n; ++i) { len[i] = 0; mark[i] = -1; }
  for (int k = 0; k < nz; ++k) {
    int i = irn[k] - 1, j = icn[k] - 1;
    if (i == j) { where[2 * k] = where[2 * k + 1] = -1; continue; }
    where[2 * k] = ptr[i] + len[i]; raw[ptr[i] + len[i]++] = j;
    where[2 * k + 1] = ptr[j] + len[j]; raw[ptr[j] + len[j]++] = i;
  }
  int out = 0;
  for (int i = 0; i < n; ++i) {
    start[i] = out;
    for (int p = ptr[i]; p < ptr[i + 1]; ++p) {
      int j = raw[p];
      if (mark[j] < start[i]) { mark[j] = out; idx[out++] = j; }
      raw[p] = mark[j];  /* raw slot -> merged slot */
    }
  }
  start[n] = out;
  for (int k = 0; k < 2 * nz; ++k)
    if (where[k] >= 0) where[k] = raw[where[k]];
  memcpy(ptr, start, sizeof(int) * (size_t)(n + 1));
}

/* Chooses the sparse pivots, in order, into order[] as (kind, node) pairs: PIV1 for a 1x1
 * pivot, 2 + 2 * leaf for the 2x2 pivot of a leaf and its row. With values (val not NULL)
 * each passes the threshold test and diag[] is updated by the leaves' pivots; without,
 * every structurally possible one is taken (to size the workspace). inv gets each 2x2
 * pivot's inverse (three numbers). state (n) and pinned (n) are scratch. */
static int choose(int n, const int *ptr, const int *idx, double *diag, const double *val,
                  double u, int *state, int *pinned, int *order, double *inv) {
  int npiv = 0;
  for (int i = 0; i < n; ++i) { state[i] = DENSE; pinned[i] = 0; }
  for (int b = 0; b < n; ++b) {
    int deg = ptr[b + 1] - ptr[b];
    if (state[b] != DENSE || deg == 0) continue;
    int failing = -1, nfailing = 0, nleaves = 0;
    for (int p = ptr[b]; p < ptr[b + 1]; ++p) {
      int l = idx[p];
      if (ptr[l + 1] - ptr[l] != 1 || state[l] != DENSE) continue;
      if (deg == 1 && l < b) continue; /* an isolated pair: the lower index is the row */
      nleaves++;
      if (val) {
        double c = val[ptr[l]];
        if (!(fabs(diag[l]) > 0.0 && fabs(diag[l]) >= u * fabs(c))) {
          failing = l; nfailing++;
          continue;
        }
        diag[b] -= c * c / diag[l];
      }
      state[l] = SPARSE;
      order[2 * npiv] = PIV1; order[2 * npiv + 1] = l; npiv++;
    }
    if (nleaves == 0 || pinned[b] || nfailing > 1) continue;
    double colmax = 0.0; /* over the rows b's pivot updates */
    if (val)
      for (int p = ptr[b]; p < ptr[b + 1]; ++p)
        if (state[idx[p]] == DENSE && idx[p] != failing) colmax = fmax(colmax, fabs(val[p]));
    if (nfailing == 1) {
      int l = failing;
      if (val) {
        double a = diag[l], c = val[ptr[l]], d = diag[b];
        double det = a * d - c * c;
        if (!(fabs(det) > 0.0)) continue;
        double i11 = d / det, i12 = -c / det, i22 = a / det;
        if (colmax * fmax(fabs(i12), fabs(i22)) * u > 1.0) continue;
        inv[3 * npiv] = i11; inv[3 * npiv + 1] = i12; inv[3 * npiv + 2] = i22;
      }
      state[l] = SPARSE; state[b] = SPARSE;
      order[2 * npiv] = PIV2 + 2 * l; order[2 * npiv + 1] = b; npiv++;
    } else {
      if (val && !(fabs(diag[b]) > 0.0 && u * colmax <= fabs(diag[b]))) continue;
      state[b] = SPARSE;
      order[2 * npiv] = PIV1; order[2 * npiv + 1] = b; npiv++;
    }
    for (int p = ptr[b]; p < ptr[b + 1]; ++p)
      if (state[idx[p]] == DENSE) pinned[idx[p]] = 1;
  }
  return npiv;
}

void ma27ad_(int *N, int *NZ, const int *IRN, const int *ICN, int *IW, int *LIW, int *IKEEP,
             int *IW1, int *NSTEPS, int *IFLAG, int *ICNTL, double *CNTL, int *INFO,
             double *OPS) {
  (void)IW; (void)LIW; (void)IW1; (void)ICNTL; (void)CNTL;
  int n = *N, nz = *NZ;
  for (int i = 0; i < 20; ++i) INFO[i] = 0;
  *OPS = 0.0;
  *NSTEPS = 1;
  for (int k = 0; k < nz; ++k)
    if (IRN[k] < 1 || IRN[k] > n || ICN[k] < 1 || ICN[k] > n) {
      INFO[0] = *IFLAG = 1;  /* MA27's "index out of range" */
      return;
    }
  /* Ipopt replaces IW after this call: the structural choice, to size the workspaces,
   * runs in memory of its own */
  size_t ints = (size_t)(n + 1) + 4 * (size_t)nz + (5 * (size_t)n + 2 * (size_t)nz + 1) +
                2 * (size_t)n;
  int *buf = (int *)malloc(sizeof(int) * ints);
  if (!buf) { INFO[0] = *IFLAG = -3; return; }
  int *ptr = buf, *idx = ptr + n + 1, *where = idx + 2 * (long)nz;
  int *scratch = where + 2 * (long)nz, *order = scratch + 5 * (long)n + 2 * (long)nz + 1;
  pattern(n, nz, IRN, ICN, ptr, idx, where, scratch);
  choose(n, ptr, idx, NULL, NULL, 0.0, scratch, scratch + n, order, NULL);
  int m = 0;
  for (int i = 0; i < n; ++i) m += scratch[i] == DENSE;
  free(buf);
  for (int i = 0; i < 3 * n; ++i) IKEEP[i] = 0;
  *IFLAG = 0;
  /* Ipopt reserves five times what is asked: room for the rows whose pivots fail */
  int m_room = m + (n - m) / 4;
  if (m_room > n) m_room = n;
  long la = real_need(nz, n, m_room), liw = int_need(nz, n);
  INFO[4] = (int)(la / 5 + 1);
  INFO[5] = (int)(liw / 5 + 1);
}

static void count_block(double a, double b, double d, int *neg) {
  double det = a * d - b * b;
  if (det < 0.0) *neg += 1;
  else if (a + d < 0.0) *neg += 2;
}

void ma27bd_(int *N, int *NZ, const int *IRN, const int *ICN, double *A, int *LA, int *IW,
             int *LIW, int *IKEEP, int *NSTEPS, int *MAXFRT, int *IW1, int *ICNTL,
             double *CNTL, int *INFO) {
  (void)IKEEP; (void)NSTEPS; (void)IW1; (void)ICNTL;
  int n = *N, nz = *NZ;
  for (int i = 0; i < 20; ++i) INFO[i] = 0;
  *MAXFRT = 1;
  long liw = int_need(nz, n);
  if (*LIW < liw) { INFO[0] = -3; INFO[1] = (int)liw; return; }
  if (*LA < real_need(nz, n, 0)) { INFO[0] = -4; INFO[1] = (int)real_need(nz, n, n); return; }
  double u = CNTL[0];
  if (u < 0.0) u = 0.0;
  if (u > 0.5) u = 0.5;
  struct layout l = lay_out(n, nz, 0, IW, A);
  pattern(n, nz, IRN, ICN, l.ptr, l.idx, l.where, l.scratch);
  int nnz = l.ptr[n];
  memset(l.val, 0, sizeof(double) * (size_t)nnz);
  memset(l.diag, 0, sizeof(double) * (size_t)n);
  for (int k = 0; k < nz; ++k) {
    if (l.where[2 * k] < 0) { l.diag[IRN[k] - 1] += A[k]; continue; }
    l.val[l.where[2 * k]] += A[k];
    l.val[l.where[2 * k + 1]] += A[k];
  }
  int *state = l.scratch, *pinned = l.scratch + n;
  int npiv = choose(n, l.ptr, l.idx, l.diag, l.val, u, state, pinned, l.order, l.inv);
  int m = 0;
  for (int i = 0; i < n; ++i) l.pos[i] = state[i] == DENSE ? m++ : -1;
  if (*LA < real_need(nz, n, m)) { INFO[0] = -4; INFO[1] = (int)real_need(nz, n, m); return; }
  l = lay_out(n, nz, m, IW, A);
  for (int i = 0; i < n; ++i) l.step[i] = npiv;
  int neg = 0;
  for (int s = 0; s < npiv; ++s) {
    int kind = l.order[2 * s], v = l.order[2 * s + 1];
    l.step[v] = s;
    if (kind == PIV1) {
      if (l.diag[v] < 0.0) neg++;
    } else {
      l.step[(kind - PIV2) / 2] = s;
      const double *iv = l.inv + 3 * s;
      count_block(iv[0], iv[1], iv[2], &neg);  /* an inverse has its matrix's inertia */
    }
  }
  /* the dense part: its own entries, the leaves' updates (in diag) and the rows' */
  double *S = l.dense;
  memset(S, 0, sizeof(double) * (size_t)m * (size_t)m);
  for (int i = 0; i < n; ++i) {
    int pi = l.pos[i];
    if (pi < 0) continue;
    S[(long)pi * m + pi] = l.diag[i];
    for (int p = l.ptr[i]; p < l.ptr[i + 1]; ++p) {
      int pj = l.pos[l.idx[p]];
      if (pj > pi) S[(long)pi * m + pj] = l.val[p];  /* column pi, row pj: the lower part */
    }
  }
  for (int s = 0; s < npiv; ++s) {
    int kind = l.order[2 * s], v = l.order[2 * s + 1];
    if (kind == PIV1 && l.ptr[v + 1] - l.ptr[v] == 1 && l.step[l.idx[l.ptr[v]]] > s)
      continue;  /* a leaf: its update is in its row's diag already */
    double f = kind == PIV1 ? 1.0 / l.diag[v] : l.inv[3 * s + 2];
    for (int p = l.ptr[v]; p < l.ptr[v + 1]; ++p) {
      int pi = l.pos[l.idx[p]];
      if (pi < 0) continue;
      double gi = l.val[p] * f;
      for (int q = l.ptr[v]; q < l.ptr[v + 1]; ++q) {
        int pj = l.pos[l.idx[q]];
        if (pj >= pi) S[(long)pi * m + pj] -= gi * l.val[q];
      }
    }
  }
  if (m > 0) {
    /* equilibrate (each row and column by the root of its largest entry: a congruence,
     * so the same inertia), so that a pivot can be judged against 1 */
    double *sc = l.scale;
    for (int i = 0; i < m; ++i) sc[i] = 0.0;
    for (int j = 0; j < m; ++j)
      for (int i = j; i < m; ++i) {
        double v = fabs(S[(long)j * m + i]);
        if (v > sc[i]) sc[i] = v;
        if (v > sc[j]) sc[j] = v;
      }
    for (int i = 0; i < m; ++i) sc[i] = sc[i] > 0.0 ? 1.0 / sqrt(sc[i]) : 1.0;
    for (int j = 0; j < m; ++j)
      for (int i = j; i < m; ++i) S[(long)j * m + i] *= sc[i] * sc[j];
    int info = 0, lwork = LWORK_PER_ROW * (m + 1);
    dsytrf_("L", &m, S, &m, l.ipiv, l.work, &lwork, &info);
    if (info > 0) { INFO[0] = -5; INFO[1] = info; return; }  /* singular */
    if (info < 0) { INFO[0] = -1; INFO[1] = info; return; }
    for (int k = 0; k < m;) {
      if (l.ipiv[k] > 0) {
        double d = S[(long)k * m + k];
        if (fabs(d) <= NULL_PIVOT) { INFO[0] = -5; INFO[1] = k + 1; return; }
        if (d < 0.0) neg++;
        k += 1;
      } else {
        double a = S[(long)k * m + k], b = S[(long)k * m + k + 1];
        double d = S[(long)(k + 1) * m + k + 1];
        double half = 0.5 * (a - d), big = fabs(0.5 * (a + d)) + sqrt(half * half + b * b);
        if (fabs(a * d - b * b) <= NULL_PIVOT * big) { INFO[0] = -5; INFO[1] = k + 1; return; }
        count_block(a, b, d, &neg);
        k += 2;
      }
    }
  }
  IW[H_N] = n; IW[H_M] = m; IW[H_NPIV] = npiv; IW[H_NZ] = nz;
  INFO[0] = 0;
  INFO[1] = n;       /* the rank */
  INFO[14] = neg;    /* MA27's INFO(15): the negative eigenvalues */
}

void ma27cd_(int *N, double *A, int *LA, int *IW, int *LIW, double *W, int *MAXFRT,
             double *RHS, int *IW1, int *NSTEPS, int *ICNTL, int *INFO) {
  (void)N; (void)LA; (void)LIW; (void)W; (void)MAXFRT; (void)IW1; (void)NSTEPS; (void)ICNTL;
  (void)INFO;
  int n = IW[H_N], m = IW[H_M], npiv = IW[H_NPIV], nz = IW[H_NZ];
  struct layout l = lay_out(n, nz, m, IW, A);
  double *x = RHS;
  for (int s = 0; s < npiv; ++s) {  /* forward: L y = b, then the sparse pivots' D */
    int kind = l.order[2 * s], v = l.order[2 * s + 1];
    if (kind == PIV1) {
      double r = x[v], f = r / l.diag[v];
      for (int p = l.ptr[v]; p < l.ptr[v + 1]; ++p)
        if (l.step[l.idx[p]] > s) x[l.idx[p]] -= l.val[p] * f;
      x[v] = f;
    } else {
      int lf = (kind - PIV2) / 2;
      const double *iv = l.inv + 3 * s;
      double rl = x[lf], rb = x[v];
      double t = iv[1] * rl + iv[2] * rb;
      for (int p = l.ptr[v]; p < l.ptr[v + 1]; ++p)
        if (l.step[l.idx[p]] > s) x[l.idx[p]] -= l.val[p] * t;
      x[lf] = iv[0] * rl + iv[1] * rb;
      x[v] = t;
    }
  }
  if (m > 0) {
    for (int i = 0; i < n; ++i)
      if (l.pos[i] >= 0) l.gather[l.pos[i]] = x[i] * l.scale[l.pos[i]];
    int one = 1, info = 0;
    dsytrs_("L", &m, &one, l.dense, &m, l.ipiv, l.gather, &m, &info);
    for (int i = 0; i < n; ++i)
      if (l.pos[i] >= 0) x[i] = l.gather[l.pos[i]] * l.scale[l.pos[i]];
  }
  for (int s = npiv - 1; s >= 0; --s) {  /* backward: L^T x = y */
    int kind = l.order[2 * s], v = l.order[2 * s + 1];
    double sum = 0.0;
    for (int p = l.ptr[v]; p < l.ptr[v + 1]; ++p)
      if (l.step[l.idx[p]] > s) sum += l.val[p] * x[l.idx[p]];
    if (kind == PIV1) {
      x[v] -= sum / l.diag[v];
    } else {
      const double *iv = l.inv + 3 * s;
      x[(kind - PIV2) / 2] -= iv[1] * sum;
      x[v] -= iv[2] * sum;
    }
  }
}
