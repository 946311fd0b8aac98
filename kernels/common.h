/* common.h: prepended by clnerf.runtime to every kernel file.
 *
 * Build-time scalar type. The host passes -DREAL=float or -DREAL=double (and
 * -DREAL_IS_DOUBLE for the latter, which needs cl_khr_fp64). Every kernel is
 * written against `real` and its vector forms so that one source runs in
 * float64 for checking and float32 for speed.
 */
#ifndef REAL
#define REAL float
#endif

#ifdef REAL_IS_DOUBLE
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#endif

#define CLNERF_CAT_(a, b) a##b
#define CLNERF_CAT(a, b) CLNERF_CAT_(a, b)

typedef REAL real;
typedef CLNERF_CAT(REAL, 2) real2;
typedef CLNERF_CAT(REAL, 3) real3;
typedef CLNERF_CAT(REAL, 4) real4;
typedef CLNERF_CAT(REAL, 8) real8;
typedef CLNERF_CAT(REAL, 16) real16;

/* Blocked activation layout, used by every per-sample network stage:
 * 16 samples side by side in the lanes of a real16, features of one block
 * contiguous. Sample n, feature f of an F-wide activation lives at
 * BLOCKED_INDEX(n, f, F) = ((n / 16) * F + f) * 16 + n % 16.
 * N is padded to a multiple of 16; padded samples hold zeros. */
#define BLOCK 16
#define BLOCKED_INDEX(n, f, F) ((((n) / BLOCK) * (F) + (f)) * BLOCK + (n) % BLOCK)
