/* mlp.cl: dense layers y = act(x W^T + b) on blocked activations, forward and
 * backward side by side.
 *
 * Layout. Activations are real16 [NB][F]: 16 samples in the lanes of one
 * real16, the F features of a sample block contiguous (common.h). The weight
 * is row-major real [O][I] and the bias real [O]. A layer may read a second
 * input x2 (a skip connection): its I2 features follow the I1 features of x1,
 * so I = I1 + I2 and W = [W1 | W2] without any copy of the inputs.
 *
 * Padding. Padded lanes of activations and of their gradients hold zeros. The
 * forward keeps it so (act(b) != 0 would otherwise land in the padding); the
 * backward relies on it: dy = 0 there makes dz, dx and the sample sums of
 * dW and db free of padding terms.
 *
 * Performance on PoCL (DESIGN.md 5). Each work-item runs a runtime loop over
 * a reduction index with explicit real16 vectors and a register block of
 * independent accumulators; weights are read as scalars and broadcast. The
 * block sizes come from the host (clnerf/mlp.py) as build-time defines:
 *   FWD_OUTPUTS x FWD_BLOCKS  outputs x sample blocks per forward work-item
 *   DX_INPUTS x DX_BLOCKS     inputs x sample blocks per dx tile
 *   DW_OUTPUTS x DW_INPUTS    outputs x inputs per dW tile
 *   STAGE_VECTORS             real16s of local memory staging one backward chunk
 * ACTIVATION selects act (ACT_NONE, ACT_RELU or ACT_SIGMOID).
 */

#define ACT_NONE 0
#define ACT_RELU 1
#define ACT_SIGMOID 2

#if !defined(ACTIVATION) || !defined(FWD_OUTPUTS) || !defined(FWD_BLOCKS) || \
    !defined(DX_INPUTS) || !defined(DX_BLOCKS) || !defined(DW_OUTPUTS) || \
    !defined(DW_INPUTS) || !defined(STAGE_VECTORS)
#error "mlp.cl needs ACTIVATION, the register-block sizes and STAGE_VECTORS as -D defines"
#endif

#define LANE_INDEX ((real16)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15))

/* PoCL 3.0 neither inlines its builtins (min, select, fmax become calls) nor
 * unrolls constant loops by itself: the helpers below are forced inline, the
 * register-block loops unrolled, and vector selects written as ?:. */
#define INLINE inline __attribute__((always_inline))
#define UNROLL _Pragma("unroll")

/* ---- activation and its derivative, taken from the saved output y ------- */

INLINE real16 activate(real16 z)
{
#if ACTIVATION == ACT_RELU
    return z < (real16)(0) ? (real16)(0) : z; /* a NaN passes, as in torch */
#elif ACTIVATION == ACT_SIGMOID
    return (real16)(1) / ((real16)(1) + exp(-z));
#else
    return z;
#endif
}

/* dz = dy * act'(z) written in y = act(z): relu' = [y > 0], sigmoid' = y (1 - y). */
INLINE real16 activation_grad(real16 dy, real16 y)
{
#if ACTIVATION == ACT_RELU
    return y > (real16)(0) ? dy : (real16)(0);
#elif ACTIVATION == ACT_SIGMOID
    return dy * y * ((real16)(1) - y);
#else
    return dy;
#endif
}

/* v with the lanes of block nb that lie past the n true samples set to 0. */
INLINE real16 zero_padding(real16 v, int nb, int n)
{
    return LANE_INDEX < (real16)((real)(n - nb * BLOCK)) ? v : (real16)(0);
}

/* Index i clamped to last: tail work-items compute on the last valid row,
 * column or block and leave the result unstored. */
INLINE int clamp_index(int i, int last)
{
    return i < last ? i : last;
}

INLINE real horizontal_sum(real16 v)
{
    const real8 a = v.lo + v.hi;
    const real4 b = a.lo + a.hi;
    const real2 c = b.lo + b.hi;
    return c.x + c.y;
}

INLINE int n_blocks(int n)
{
    return (n + BLOCK - 1) / BLOCK;
}

INLINE int groups(int count, int per_group)
{
    return (count + per_group - 1) / per_group;
}

/* ---- forward: y = act(x1 W1^T + x2 W2^T + b) ----------------------------- */

/* acc[b][r] += sum_{i < width} x[blk[b]][i] * w[r][i] for one input segment:
 * x: real16 [NB][width]; w[r]: row of output r, at the segment's first column. */
INLINE void forward_accumulate(real16 acc[FWD_BLOCKS][FWD_OUTPUTS],
                               __global const real16 *x, int width,
                               const int blk[FWD_BLOCKS],
                               __global const real *w[FWD_OUTPUTS])
{
    __global const real16 *xb[FWD_BLOCKS];
    UNROLL for (int b = 0; b < FWD_BLOCKS; ++b)
        xb[b] = x + blk[b] * width;
    for (int i = 0; i < width; ++i) {
        real16 xv[FWD_BLOCKS];
        UNROLL for (int b = 0; b < FWD_BLOCKS; ++b)
            xv[b] = xb[b][i];
        UNROLL for (int r = 0; r < FWD_OUTPUTS; ++r) {
            const real wv = w[r][i];
            UNROLL for (int b = 0; b < FWD_BLOCKS; ++b)
                acc[b][r] = xv[b] * wv + acc[b][r];
        }
    }
}

/* One work-item: FWD_OUTPUTS outputs (dim 0) of FWD_BLOCKS sample blocks
 * (dim 1). x1: real16 [NB][I1]; x2: real16 [NB][I2] (I2 = 0: unused);
 * weight: real [O][I1 + I2]; bias: real [O]; y: real16 [NB][O]. */
__kernel void dense_forward(__global const real16 *x1, int I1,
                            __global const real16 *x2, int I2,
                            __global const real *weight, __global const real *bias,
                            __global real16 *y, int O, int n)
{
    const int o0 = get_global_id(0) * FWD_OUTPUTS;
    const int nb0 = get_global_id(1) * FWD_BLOCKS;
    const int NB = n_blocks(n);
    if (o0 >= O || nb0 >= NB)
        return;
    int blk[FWD_BLOCKS];
    UNROLL for (int b = 0; b < FWD_BLOCKS; ++b)
        blk[b] = clamp_index(nb0 + b, NB - 1);
    __global const real *w[FWD_OUTPUTS];
    real16 acc[FWD_BLOCKS][FWD_OUTPUTS];
    UNROLL for (int r = 0; r < FWD_OUTPUTS; ++r) {
        const int o = clamp_index(o0 + r, O - 1);
        w[r] = weight + o * (I1 + I2);
        UNROLL for (int b = 0; b < FWD_BLOCKS; ++b)
            acc[b][r] = (real16)(bias[o]);
    }
    forward_accumulate(acc, x1, I1, blk, w);
    UNROLL for (int r = 0; r < FWD_OUTPUTS; ++r)
        w[r] += I1;
    forward_accumulate(acc, x2, I2, blk, w);
    UNROLL for (int b = 0; b < FWD_BLOCKS; ++b)
        UNROLL for (int r = 0; r < FWD_OUTPUTS; ++r)
            if (nb0 + b < NB && o0 + r < O)
                y[(nb0 + b) * O + o0 + r] = zero_padding(activate(acc[b][r]), nb0 + b, n);
}

/* ---- backward -------------------------------------------------------------
 * With dz = dy * act'(z):
 *   dx1 = dz W1,  dx2 = dz W2,  dW = dz^T [x1 | x2],  db = sum_n dz,
 * i.e. [dW | db] is the gradient of the augmented weight [W | b] of the
 * augmented input [x1 | x2 | 1]. One work-group per chunk of sample blocks
 * stages the chunk in local memory (dz computed once per element, read from
 * memory once for all three products), then computes the chunk's input
 * gradients and its partial sums of [dW | db]: the sample reduction has no
 * atomics; dense_sum_partials adds the chunks. Staging also transposes the
 * chunk so that a dW tile streams contiguous rows: in the blocked layout a
 * feature's successive blocks lie F * 64 bytes apart, which for F a multiple
 * of 64 maps them all onto one L1 cache set. */

/* Stage one chunk of count sample blocks into local memory, transposed so
 * that a feature's blocks are contiguous: dz_s[o][c] = dz of block
 * nb_begin + c, x_s[i][c] = [x1 | x2 | 1] (row I1 + I2 is the constant input
 * 1 whose weight is the bias). Row stride: chunk_blocks. */
INLINE void stage_chunk(__global const real16 *dy, __global const real16 *y, int O,
                        __global const real16 *x1, int I1, __global const real16 *x2,
                        int I2, int nb_begin, int count, int chunk_blocks,
                        __local real16 *dz_s, __local real16 *x_s)
{
    for (int c = get_local_id(0); c < count; c += get_local_size(0)) {
        const int nb = nb_begin + c;
        for (int o = 0; o < O; ++o)
            dz_s[o * chunk_blocks + c] = activation_grad(dy[nb * O + o], y[nb * O + o]);
        for (int i = 0; i < I1; ++i)
            x_s[i * chunk_blocks + c] = x1[nb * I1 + i];
        for (int i = 0; i < I2; ++i)
            x_s[(I1 + i) * chunk_blocks + c] = x2[nb * I2 + i];
        x_s[(I1 + I2) * chunk_blocks + c] = (real16)(1);
    }
}

/* One dW tile: outputs o0.. and augmented inputs i0.. summed over the staged
 * chunk, stored to partial_w[o][i] (i < I) or partial_b[o] (i == I). */
INLINE void weight_tile(__local const real16 *dz_s, __local const real16 *x_s, int O, int I,
                        int o0, int i0, int count, int chunk_blocks,
                        __global real *partial_w, __global real *partial_b)
{
    __local const real16 *dz_row[DW_OUTPUTS], *x_row[DW_INPUTS];
    UNROLL for (int a = 0; a < DW_OUTPUTS; ++a)
        dz_row[a] = dz_s + clamp_index(o0 + a, O - 1) * chunk_blocks;
    UNROLL for (int k = 0; k < DW_INPUTS; ++k)
        x_row[k] = x_s + clamp_index(i0 + k, I) * chunk_blocks;
    real16 acc[DW_OUTPUTS][DW_INPUTS];
    UNROLL for (int a = 0; a < DW_OUTPUTS; ++a)
        UNROLL for (int k = 0; k < DW_INPUTS; ++k)
            acc[a][k] = (real16)(0);
    for (int c = 0; c < count; ++c) {
        real16 dz[DW_OUTPUTS], xv[DW_INPUTS];
        UNROLL for (int a = 0; a < DW_OUTPUTS; ++a)
            dz[a] = dz_row[a][c];
        UNROLL for (int k = 0; k < DW_INPUTS; ++k)
            xv[k] = x_row[k][c];
        UNROLL for (int a = 0; a < DW_OUTPUTS; ++a)
            UNROLL for (int k = 0; k < DW_INPUTS; ++k)
                acc[a][k] = dz[a] * xv[k] + acc[a][k];
    }
    UNROLL for (int a = 0; a < DW_OUTPUTS; ++a)
        UNROLL for (int k = 0; k < DW_INPUTS; ++k) {
            const int o = o0 + a, i = i0 + k;
            if (o < O && i < I)
                partial_w[o * I + i] = horizontal_sum(acc[a][k]);
            else if (o < O && i == I)
                partial_b[o] = horizontal_sum(acc[a][k]);
        }
}

/* Input-gradient tile: inputs i0.. (of a segment of width columns starting
 * at column col of W) of the chunk's blocks c0..:
 * dx[nb][i] (+)= sum_o dz_s[o][nb - nb_begin] W[o][col + i]. */
INLINE void input_tile(__local const real16 *dz_s, int O, int count, int chunk_blocks,
                       int c0, __global const real *weight, int stride, int col,
                       int width, int i0, __global real16 *dx, int nb_begin,
                       int accumulate)
{
    int c[DX_BLOCKS];
    UNROLL for (int b = 0; b < DX_BLOCKS; ++b)
        c[b] = clamp_index(c0 + b, count - 1);
    int cols[DX_INPUTS];
    UNROLL for (int r = 0; r < DX_INPUTS; ++r)
        cols[r] = clamp_index(i0 + r, width - 1);
    real16 acc[DX_BLOCKS][DX_INPUTS];
    UNROLL for (int b = 0; b < DX_BLOCKS; ++b)
        UNROLL for (int r = 0; r < DX_INPUTS; ++r)
            acc[b][r] = accumulate ? dx[(nb_begin + c[b]) * width + cols[r]] : (real16)(0);
    for (int o = 0; o < O; ++o) {
        __global const real *wrow = weight + o * stride + col;
        real16 dz[DX_BLOCKS];
        UNROLL for (int b = 0; b < DX_BLOCKS; ++b)
            dz[b] = dz_s[o * chunk_blocks + c[b]];
        UNROLL for (int r = 0; r < DX_INPUTS; ++r) {
            const real wv = wrow[cols[r]];
            UNROLL for (int b = 0; b < DX_BLOCKS; ++b)
                acc[b][r] = dz[b] * wv + acc[b][r];
        }
    }
    UNROLL for (int b = 0; b < DX_BLOCKS; ++b)
        UNROLL for (int r = 0; r < DX_INPUTS; ++r)
            if (c0 + b < count && i0 + r < width)
                dx[(nb_begin + c0 + b) * width + i0 + r] = acc[b][r];
}

/* This work-item's share [begin, end) of `tiles` tiles: a contiguous range,
 * so that its successive tiles reuse each other's rows in the L1 cache. */
INLINE int2 tile_range(int tiles)
{
    const int per_item = groups(tiles, get_local_size(0));
    const int begin = get_local_id(0) * per_item;
    return (int2)(begin, min(tiles, begin + per_item));
}

/* The gradient of one input segment (columns [col, col + width) of W) for the
 * chunk's blocks, DX_BLOCKS x DX_INPUTS per tile. */
INLINE void input_grad(__local const real16 *dz_s, int O, int count, int chunk_blocks,
                       __global const real *weight, int stride, int col, int width,
                       __global real16 *dx, int nb_begin, int accumulate)
{
    const int column_groups = groups(width, DX_INPUTS);
    const int2 range = tile_range(groups(count, DX_BLOCKS) * column_groups);
    for (int t = range.x; t < range.y; ++t)
        input_tile(dz_s, O, count, chunk_blocks, (t / column_groups) * DX_BLOCKS, weight,
                   stride, col, width, (t % column_groups) * DX_INPUTS, dx, nb_begin,
                   accumulate);
}

/* One work-group per chunk of chunk_blocks sample blocks (dim 1): stage the
 * chunk, then compute dx1 and dx2 (when need_dx1, need_dx2; accumulate != 0
 * adds to them) and the chunk's partial sums of [dW | db].
 * dy, y: real16 [NB][O]; x1: real16 [NB][I1]; x2: real16 [NB][I2];
 * weight: real [O][I1 + I2]; dx1: real16 [NB][I1]; dx2: real16 [NB][I2];
 * partial_w: real [chunks][w_stride] ([O][I1 + I2] used per chunk);
 * partial_b: real [chunks][b_stride] ([O] used per chunk). */
__kernel void dense_backward(__global const real16 *dy, __global const real16 *y, int O,
                             __global const real16 *x1, int I1,
                             __global const real16 *x2, int I2,
                             __global const real *weight, int n, int chunk_blocks,
                             __global real16 *dx1, int need_dx1,
                             __global real16 *dx2, int need_dx2, int accumulate,
                             __global real *partial_w, int w_stride,
                             __global real *partial_b, int b_stride)
{
    __local real16 staged[STAGE_VECTORS];
    const int I = I1 + I2, chunk = get_group_id(1);
    const int nb_begin = chunk * chunk_blocks;
    const int count = min(chunk_blocks, n_blocks(n) - nb_begin);
    __local real16 *dz_s = staged, *x_s = staged + O * chunk_blocks;
    stage_chunk(dy, y, O, x1, I1, x2, I2, nb_begin, count, chunk_blocks, dz_s, x_s);
    barrier(CLK_LOCAL_MEM_FENCE);
    if (need_dx1)
        input_grad(dz_s, O, count, chunk_blocks, weight, I, 0, I1, dx1, nb_begin, accumulate);
    if (need_dx2)
        input_grad(dz_s, O, count, chunk_blocks, weight, I, I1, I2, dx2, nb_begin, accumulate);
    const int column_groups = groups(I + 1, DW_INPUTS);
    const int2 range = tile_range(groups(O, DW_OUTPUTS) * column_groups);
    for (int t = range.x; t < range.y; ++t)
        weight_tile(dz_s, x_s, O, I, (t / column_groups) * DW_OUTPUTS,
                    (t % column_groups) * DW_INPUTS, count, chunk_blocks,
                    partial_w + chunk * w_stride, partial_b + chunk * b_stride);
}

/* out[p] = sum_c partial[c][p] for p < P, 16 consecutive p per work-item.
 * partial: real16 [chunks][stride16] (P <= 16 stride16); out: real [P]. */
__kernel void dense_sum_partials(__global const real16 *partial, int stride16, int chunks,
                                 __global real *out, int P)
{
    const int g = get_global_id(0);
    if (g * BLOCK >= P)
        return;
    real16 sum = (real16)(0);
    for (int c = 0; c < chunks; ++c)
        sum += partial[c * stride16 + g];
    if ((g + 1) * BLOCK <= P) {
        vstore16(sum, g, out);
    } else {
        real lanes[BLOCK];
        vstore16(sum, 0, lanes);
        for (int k = 0; k < P - g * BLOCK; ++k)
            out[g * BLOCK + k] = lanes[k];
    }
}
