/* encoding_sh.cl: real spherical harmonics of bands 0..3 (16 values) of unit
 * directions, forward only (no parameter lies upstream of a direction).
 *
 * The basis is tiny-cuda-nn's SphericalHarmonics encoding of degree 4 (the
 * polynomials of Sloan, "Stupid Spherical Harmonics Tricks", appendix A1),
 * applied to the unit direction (x, y, z) itself (tiny-cuda-nn maps its
 * [0, 1] inputs by 2 v - 1 first):
 * Y0 (band 0), Y1..Y3 (band 1), Y4..Y8 (band 2) and Y9..Y15 (band 3) are
 * the polynomials written below, orthonormal over the unit sphere; the z^2
 * forms of Y6 and Y11..Y13 use x^2 + y^2 + z^2 = 1, so inputs must be unit
 * vectors.
 * One work-item per sample block, the 16 samples in the lanes of a real16;
 * padding samples (n >= n_samples) give 0. Rows go through real16 pointers
 * (buffers start at CL_DEVICE_MEM_BASE_ADDR_ALIGN >= sizeof(long16)).
 * Bounded by limit (common.h, "Bounded kernels").
 * d: real [NB, 3, 16]; sh: real [NB, 16, 16]; limit: int32 [1].
 */

#define SH_OUTPUTS 16

__kernel void sh_encode_forward(int n_samples, __global const int* restrict limit,
                                __global const real16* restrict d,
                                __global real16* restrict sh)
{
    n_samples = min(n_samples, limit[0]);
    const int block = tail_first_global_id(0);
    if (block * BLOCK >= n_samples)
        return;
    const real16 x = d[3 * block], y = d[3 * block + 1], z = d[3 * block + 2];
    const real16 xy = x * y, xz = x * z, yz = y * z, x2 = x * x, y2 = y * y, z2 = z * z;
    const lane_mask valid = sample_lanes(block, n_samples);
    __global real16* out = sh + SH_OUTPUTS * block;
#define SH_STORE(k, value) out[k] = valid ? (value) : (real16)0
    /* band 0: 1 / (2 sqrt(pi)) */
    SH_STORE(0, (real16)(real)0.28209479177387814);
    /* band 1: sqrt(3) / (2 sqrt(pi)) (-y, z, -x) */
    SH_STORE(1, (real)-0.48860251190291987 * y);
    SH_STORE(2, (real)0.48860251190291987 * z);
    SH_STORE(3, (real)-0.48860251190291987 * x);
    /* band 2: sqrt(15) / (2 sqrt(pi)) (xy, -yz, -xz); sqrt(5) (3 z^2 - 1) /
     * (4 sqrt(pi)); sqrt(15) (x^2 - y^2) / (4 sqrt(pi)) */
    SH_STORE(4, (real)1.0925484305920792 * xy);
    SH_STORE(5, (real)-1.0925484305920792 * yz);
    SH_STORE(6, (real)0.94617469575755997 * z2 - (real)0.31539156525251999);
    SH_STORE(7, (real)-1.0925484305920792 * xz);
    SH_STORE(8, (real)0.54627421529603959 * (x2 - y2));
    /* band 3: constants sqrt(70) / (8 sqrt(pi)), sqrt(105) / (2 sqrt(pi)),
     * sqrt(42) / (8 sqrt(pi)), sqrt(7) / (4 sqrt(pi)), sqrt(42) / (8 sqrt(pi)),
     * sqrt(105) / (4 sqrt(pi)), sqrt(70) / (8 sqrt(pi)) */
    SH_STORE(9, (real)0.59004358992664352 * y * (y2 - (real)3 * x2));
    SH_STORE(10, (real)2.8906114426405538 * xy * z);
    SH_STORE(11, (real)0.45704579946446572 * y * ((real)1 - (real)5 * z2));
    SH_STORE(12, (real)0.3731763325901154 * z * ((real)5 * z2 - (real)3));
    SH_STORE(13, (real)0.45704579946446572 * x * ((real)1 - (real)5 * z2));
    SH_STORE(14, (real)1.4453057213202769 * z * (x2 - y2));
    SH_STORE(15, (real)0.59004358992664352 * x * ((real)3 * y2 - x2));
#undef SH_STORE
}
