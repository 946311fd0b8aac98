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
 *
 * The forward and backward kernels are bounded by limit (common.h, "Bounded
 * kernels"); the backward's chunks past the bound write zero partial sums,
 * which dense_sum_partials adds like any other.
 *
 * Fused MLP (built with N_LAYERS defined instead of ACTIVATION). A whole
 * network of at most MAX_LAYERS layers of small width runs as one forward and
 * one backward kernel; its shape is compile-time: LAYER_IN, LAYER_OUT and
 * LAYER_ACT list each layer's inputs, outputs and activation (padded to
 * MAX_LAYERS entries), N_INPUT of layer 0's LAYER_IN[0] inputs come from x
 * and the rest from a second input `extra` (no gradient), and MAX_WIDTH
 * bounds every LAYER_IN and LAYER_OUT. The per-layer kernels' register-block
 * sizes and STAGE_VECTORS are defined too.
 */

#define ACT_NONE 0
#define ACT_RELU 1
#define ACT_SIGMOID 2

#if !(defined(ACTIVATION) || defined(N_LAYERS)) || !defined(FWD_OUTPUTS) || \
    !defined(FWD_BLOCKS) || !defined(DX_INPUTS) || !defined(DX_BLOCKS) || \
    !defined(DW_OUTPUTS) || !defined(DW_INPUTS) || !defined(STAGE_VECTORS)
#error "mlp.cl needs ACTIVATION or N_LAYERS, the register-block sizes and STAGE_VECTORS as -D defines"
#endif

#define LANE_INDEX ((real16)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15))

/* PoCL 3.0 neither inlines its builtins (min, select, fmax become calls) nor
 * unrolls constant loops by itself: the helpers below are forced inline, the
 * register-block loops unrolled, and vector selects written as ?:. */
#define INLINE inline __attribute__((always_inline))
#define UNROLL _Pragma("unroll")

/* ---- activation and its derivative, taken from the saved output y ------- */

/* act(z) for act = ACT_* (a compile-time constant at every call). */
INLINE real16 activate(real16 z, int act)
{
    if (act == ACT_RELU)
        return z < (real16)(0) ? (real16)(0) : z; /* a NaN passes, as in torch */
    if (act == ACT_SIGMOID)
        return (real16)(1) / ((real16)(1) + exp(-z));
    return z;
}

/* dz = dy * act'(z) written in y = act(z): relu' = [y > 0], sigmoid' = y (1 - y). */
INLINE real16 activation_grad(real16 dy, real16 y, int act)
{
    if (act == ACT_RELU)
        return y > (real16)(0) ? dy : (real16)(0);
    if (act == ACT_SIGMOID)
        return dy * y * ((real16)(1) - y);
    return dy;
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

/* The lanes summed as a tree (lane i + lane i + 8, then + 4, + 2, + 1).
 * Written with component lists rather than .lo/.hi: those are shuffles with
 * an undefined second operand, which Oclgrind 21.10's uninitialised-value
 * check takes as making the whole sum undefined (compiled code is the same). */
INLINE real horizontal_sum(real16 v)
{
    const real8 a = (real8)(v.s0, v.s1, v.s2, v.s3, v.s4, v.s5, v.s6, v.s7) +
                    (real8)(v.s8, v.s9, v.sa, v.sb, v.sc, v.sd, v.se, v.sf);
    const real4 b = (real4)(a.s0, a.s1, a.s2, a.s3) + (real4)(a.s4, a.s5, a.s6, a.s7);
    const real2 c = (real2)(b.s0, b.s1) + (real2)(b.s2, b.s3);
    return c.s0 + c.s1;
}

INLINE int n_blocks(int n)
{
    return (n + BLOCK - 1) / BLOCK;
}

INLINE int groups(int count, int per_group)
{
    return (count + per_group - 1) / per_group;
}

/* ---- backward building blocks --------------------------------------------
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
 * of 64 maps them all onto one L1 cache set. Staged rows have stride
 * chunk_blocks: row f, column c holds feature f of the chunk's block c. */

/* Stage count blocks of a blocked real16 [NB][F] array from block nb_begin
 * on into rows [0, F) of s. */
INLINE void stage_rows(__global const real16 *a, int F, int nb_begin, int count,
                       int chunk_blocks, __local real16 *s)
{
    for (int c = get_local_id(0); c < count; c += get_local_size(0))
        for (int f = 0; f < F; ++f)
            s[f * chunk_blocks + c] = a[(nb_begin + c) * F + f];
}

/* Row r of s set to the constant input 1 (whose weight is the bias). */
INLINE void stage_ones(int r, int count, int chunk_blocks, __local real16 *s)
{
    for (int c = get_local_id(0); c < count; c += get_local_size(0))
        s[r * chunk_blocks + c] = (real16)(1);
}

/* Stage dz = act'(dy, y) of count blocks: dy, y real16 [NB][O]. */
INLINE void stage_output_grad(__global const real16 *dy, __global const real16 *y, int O,
                              int act, int nb_begin, int count, int chunk_blocks,
                              __local real16 *dz_s)
{
    for (int c = get_local_id(0); c < count; c += get_local_size(0))
        for (int o = 0; o < O; ++o) {
            const int g = (nb_begin + c) * O + o;
            dz_s[o * chunk_blocks + c] = activation_grad(dy[g], y[g], act);
        }
}

/* One dW tile: outputs o0.. and augmented inputs i0.. summed over the staged
 * chunk (x_s has I + 1 rows, the last one the constant 1), stored to
 * partial_w[o][i] (i < I) or partial_b[o] (i == I). */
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

/* This work-item's share [begin, end) of `tiles` tiles: a contiguous range,
 * so that its successive tiles reuse each other's rows in the L1 cache. */
INLINE int2 tile_range(int tiles)
{
    const int per_item = groups(tiles, get_local_size(0));
    const int begin = get_local_id(0) * per_item;
    return (int2)(begin, min(tiles, begin + per_item));
}

/* The partial sums of [dW | db] of the staged chunk, DW_OUTPUTS x DW_INPUTS
 * per tile, shared out among the work-group. */
INLINE void weight_grad(__local const real16 *dz_s, __local const real16 *x_s, int O, int I,
                        int count, int chunk_blocks, __global real *partial_w,
                        __global real *partial_b)
{
    const int column_groups = groups(I + 1, DW_INPUTS);
    const int2 range = tile_range(groups(O, DW_OUTPUTS) * column_groups);
    for (int t = range.x; t < range.y; ++t)
        weight_tile(dz_s, x_s, O, I, (t / column_groups) * DW_OUTPUTS,
                    (t % column_groups) * DW_INPUTS, count, chunk_blocks,
                    partial_w, partial_b);
}

/* One input-gradient tile of the staged chunk: tile t of the
 * DX_BLOCKS x DX_INPUTS tiles of the inputs [0, width) (columns
 * [col, col + width) of W, row stride `stride`) and the chunk's blocks,
 * acc[b][r] = sum_o dz_s[o][c0 + b] W[o][col + i0 + r] (c0, i0 returned;
 * blocks and inputs past the ends are computed clamped, for the caller not
 * to store). */
INLINE int2 input_tile(__local const real16 *dz_s, int O, int count, int chunk_blocks,
                       __global const real *weight, int stride, int col, int width, int t,
                       real16 acc[DX_BLOCKS][DX_INPUTS])
{
    const int column_groups = groups(width, DX_INPUTS);
    const int c0 = (t / column_groups) * DX_BLOCKS, i0 = (t % column_groups) * DX_INPUTS;
    int c[DX_BLOCKS];
    UNROLL for (int b = 0; b < DX_BLOCKS; ++b)
        c[b] = clamp_index(c0 + b, count - 1);
    int cols[DX_INPUTS];
    UNROLL for (int r = 0; r < DX_INPUTS; ++r)
        cols[r] = clamp_index(i0 + r, width - 1);
    UNROLL for (int b = 0; b < DX_BLOCKS; ++b)
        UNROLL for (int r = 0; r < DX_INPUTS; ++r)
            acc[b][r] = (real16)(0);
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
    return (int2)(c0, i0);
}

/* This work-item's input-gradient tiles of a segment of `width` inputs. */
#define INPUT_TILES(count, width) \
    tile_range(groups(count, DX_BLOCKS) * groups(width, DX_INPUTS))

/* dx[nb][i] (+)= the input gradient of the segment for the chunk's blocks
 * (accumulate != 0 adds). dx: real16 [NB][width]. */
INLINE void store_input_grad(__local const real16 *dz_s, int O, int count, int chunk_blocks,
                             __global const real *weight, int stride, int col, int width,
                             __global real16 *dx, int nb_begin, int accumulate)
{
    const int2 range = INPUT_TILES(count, width);
    for (int t = range.x; t < range.y; ++t) {
        real16 acc[DX_BLOCKS][DX_INPUTS];
        const int2 at = input_tile(dz_s, O, count, chunk_blocks, weight, stride, col, width,
                                   t, acc);
        UNROLL for (int b = 0; b < DX_BLOCKS; ++b)
            UNROLL for (int r = 0; r < DX_INPUTS; ++r)
                if (at.x + b < count && at.y + r < width) {
                    __global real16 *d = dx + (nb_begin + at.x + b) * width + at.y + r;
                    *d = accumulate ? *d + acc[b][r] : acc[b][r];
                }
    }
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

#ifdef ACTIVATION
/* ==== one dense layer ===================================================== */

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

/* y = act(x1 W1^T + x2 W2^T + b). One work-item: FWD_OUTPUTS outputs (dim 0)
 * of FWD_BLOCKS sample blocks (dim 1). x1: real16 [NB][I1]; x2: real16
 * [NB][I2] (I2 = 0: unused); weight: real [O][I1 + I2]; bias: real [O];
 * y: real16 [NB][O]. */
__kernel void dense_forward(__global const real16 *x1, int I1,
                            __global const real16 *x2, int I2,
                            __global const real *weight, __global const real *bias,
                            __global real16 *y, int O, int n, __global const int *limit)
{
    n = min(n, limit[0]);
    const int o0 = get_global_id(0) * FWD_OUTPUTS;
    const int nb0 = tail_first_global_id(1) * FWD_BLOCKS;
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
                y[(nb0 + b) * O + o0 + r] =
                    zero_padding(activate(acc[b][r], ACTIVATION), nb0 + b, n);
}

/* One work-group per chunk of chunk_blocks sample blocks (dim 1): stage the
 * chunk's dz and [x1 | x2 | 1], then compute dx1 and dx2 (when need_dx1,
 * need_dx2; accumulate != 0 adds to them) and the chunk's partial sums of
 * [dW | db].
 * dy, y: real16 [NB][O]; x1: real16 [NB][I1]; x2: real16 [NB][I2];
 * weight: real [O][I1 + I2]; dx1: real16 [NB][I1]; dx2: real16 [NB][I2];
 * partial_w: real [chunks][w_stride] ([O][I1 + I2] used per chunk);
 * partial_b: real [chunks][b_stride] ([O] used per chunk). */
__kernel void dense_backward(__global const real16 *dy, __global const real16 *y, int O,
                             __global const real16 *x1, int I1,
                             __global const real16 *x2, int I2,
                             __global const real *weight, int n,
                             __global const int *limit, int chunk_blocks,
                             __global real16 *dx1, int need_dx1,
                             __global real16 *dx2, int need_dx2, int accumulate,
                             __global real *partial_w, int w_stride,
                             __global real *partial_b, int b_stride)
{
    __local real16 staged[STAGE_VECTORS];
    const int I = I1 + I2, chunk = tail_first_group_id(1);
    const int nb_begin = chunk * chunk_blocks;
    const int count = clamp(n_blocks(min(n, limit[0])) - nb_begin, 0, chunk_blocks);
    __local real16 *dz_s = staged, *x_s = staged + O * chunk_blocks;
    stage_output_grad(dy, y, O, ACTIVATION, nb_begin, count, chunk_blocks, dz_s);
    stage_rows(x1, I1, nb_begin, count, chunk_blocks, x_s);
    stage_rows(x2, I2, nb_begin, count, chunk_blocks, x_s + I1 * chunk_blocks);
    stage_ones(I, count, chunk_blocks, x_s);
    barrier(CLK_LOCAL_MEM_FENCE);
    if (need_dx1)
        store_input_grad(dz_s, O, count, chunk_blocks, weight, I, 0, I1, dx1, nb_begin,
                         accumulate);
    if (need_dx2)
        store_input_grad(dz_s, O, count, chunk_blocks, weight, I, I1, I2, dx2, nb_begin,
                         accumulate);
    weight_grad(dz_s, x_s, O, I, count, chunk_blocks, partial_w + chunk * w_stride,
                partial_b + chunk * b_stride);
}
#endif /* ACTIVATION */

#ifdef N_LAYERS
/* ==== fused MLP: every layer in one forward and one backward kernel ========
 * Layer l reads in_l (in_0 = [x | extra], in_l = y_{l-1}) and writes
 * y_l = act_l(in_l W_l^T + b_l). The forward keeps a sample block's
 * activations in private memory (registers and L1) from layer to layer and
 * stores every y_l for the backward. The backward stages a chunk of sample
 * blocks once (every layer's input and the output's dz) and runs the whole
 * chain in local memory:
 *   dz_{L-1} = dy * act'(y_{L-1}),
 *   dz_{l-1} = (dz_l W_l) * act'(y_{l-1}),   dx = dz_0 W_0[:, :N_INPUT],
 * with each layer's partial sums of [dW_l | db_l] = dz_l^T [in_l | 1]. */

#define MAX_LAYERS 4
#define FUSED_TILE FWD_OUTPUTS

__constant int layer_in[MAX_LAYERS] = {LAYER_IN};
__constant int layer_out[MAX_LAYERS] = {LAYER_OUT};
__constant int layer_act[MAX_LAYERS] = {LAYER_ACT};

/* out = act(in W^T + b) for FWD_BLOCKS blocks of private activations, its
 * first `computed` of O outputs, FUSED_TILE at a time (the loop of
 * forward_accumulate on private inputs: OpenCL 1.2 has no generic address
 * space to share it); y (real16 [NB][O]) stores them for blocks nb0.. that
 * exist if `store`. in, out: real16 [FWD_BLOCKS][MAX_WIDTH] (I, O used);
 * weight: real [O][I]; bias: real [O]. */
INLINE void fused_layer(real16 in[FWD_BLOCKS][MAX_WIDTH], int I,
                        __global const real *weight_l, __global const real *bias_l, int O,
                        int computed, int act, real16 out[FWD_BLOCKS][MAX_WIDTH],
                        __global real16 *y, bool store, int nb0, int n)
{
    for (int o0 = 0; o0 < computed; o0 += FUSED_TILE) {
        __global const real *row[FUSED_TILE];
        real16 acc[FWD_BLOCKS][FUSED_TILE];
        UNROLL for (int r = 0; r < FUSED_TILE; ++r) {
            const int o = clamp_index(o0 + r, O - 1);
            row[r] = weight_l + o * I;
            UNROLL for (int b = 0; b < FWD_BLOCKS; ++b)
                acc[b][r] = (real16)(bias_l[o]);
        }
        for (int i = 0; i < I; ++i) {
            real16 xv[FWD_BLOCKS];
            UNROLL for (int b = 0; b < FWD_BLOCKS; ++b)
                xv[b] = in[b][i];
            UNROLL for (int r = 0; r < FUSED_TILE; ++r) {
                const real wv = row[r][i];
                UNROLL for (int b = 0; b < FWD_BLOCKS; ++b)
                    acc[b][r] = xv[b] * wv + acc[b][r];
            }
        }
        UNROLL for (int b = 0; b < FWD_BLOCKS; ++b)
            UNROLL for (int r = 0; r < FUSED_TILE; ++r)
                if (o0 + r < computed) {
                    const real16 v = zero_padding(activate(acc[b][r], act), nb0 + b, n);
                    out[b][o0 + r] = v;
                    if (store && nb0 + b < n_blocks(n))
                        y[(nb0 + b) * O + o0 + r] = v;
                }
    }
}

/* One work-item: FWD_BLOCKS sample blocks through every layer. A pass for
 * the backward stores every layer's outputs; one for the output alone
 * (outputs < LAYER_OUT[N_LAYERS - 1], e.g. a density pass reading output 0
 * only) stores none of the hidden layers' and computes and stores the first
 * `outputs` of the last layer's (rounded up to FUSED_TILE in the work).
 * x: real16 [NB][N_INPUT]; extra: real16 [NB][LAYER_IN[0] - N_INPUT];
 * wl: real [LAYER_OUT[l]][LAYER_IN[l]]; bl: real [LAYER_OUT[l]];
 * yl: real16 [NB][LAYER_OUT[l]] (layers past N_LAYERS: unused). */
__kernel void mlp_forward(__global const real16 *x, __global const real16 *extra,
                          __global const real *w0, __global const real *b0,
                          __global const real *w1, __global const real *b1,
                          __global const real *w2, __global const real *b2,
                          __global const real *w3, __global const real *b3,
                          __global real16 *y0, __global real16 *y1,
                          __global real16 *y2, __global real16 *y3, int n,
                          __global const int *limit, const int outputs)
{
    n = min(n, limit[0]);
    const int nb0 = tail_first_global_id(0) * FWD_BLOCKS, NB = n_blocks(n);
    if (nb0 >= NB)
        return;
    __global const real *weight[MAX_LAYERS] = {w0, w1, w2, w3};
    __global const real *bias[MAX_LAYERS] = {b0, b1, b2, b3};
    __global real16 *y[MAX_LAYERS] = {y0, y1, y2, y3};
    real16 h[2][FWD_BLOCKS][MAX_WIDTH];
    const int n_extra = layer_in[0] - N_INPUT;
    UNROLL for (int b = 0; b < FWD_BLOCKS; ++b) {
        const int nb = clamp_index(nb0 + b, NB - 1);
        for (int i = 0; i < N_INPUT; ++i)
            h[0][b][i] = x[nb * N_INPUT + i];
        for (int i = 0; i < n_extra; ++i)
            h[0][b][N_INPUT + i] = extra[nb * n_extra + i];
    }
    const bool for_backward = outputs >= layer_out[N_LAYERS - 1];
    UNROLL for (int l = 0; l < N_LAYERS; ++l) {
        const bool last = l == N_LAYERS - 1;
        fused_layer(h[l % 2], layer_in[l], weight[l], bias[l], layer_out[l],
                    last ? min(outputs, layer_out[l]) : layer_out[l], layer_act[l],
                    h[(l + 1) % 2], y[l], last || for_backward, nb0, n);
    }
}

/* Rows of the staged chunk of layer l: its input with the constant-1 row
 * (in_l, layer_in[l] + 1 rows), then its dz (layer_out[l] rows). */
INLINE int staged_rows_before(int l)
{
    int rows = 0;
    UNROLL for (int k = 0; k < MAX_LAYERS; ++k)
        if (k < l)
            rows += layer_in[k] + 1 + layer_out[k];
    return rows;
}

/* One work-group per chunk of chunk_blocks sample blocks (dim 1): stage the
 * chunk, then for l = L-1 .. 0 the partial sums of [dW_l | db_l] and dz_{l-1}
 * (dx for l = 0 when need_dx).
 * dy: real16 [NB][LAYER_OUT[L-1]]; x, extra, wl: as mlp_forward; yl: its
 * outputs; dx: real16 [NB][N_INPUT];
 * pwl: real [chunks][pw_stride_l] ([LAYER_OUT[l]][LAYER_IN[l]] per chunk);
 * pbl: real [chunks][pb_stride_l] ([LAYER_OUT[l]] per chunk). */
__kernel void mlp_backward(__global const real16 *dy,
                           __global const real16 *x, __global const real16 *extra,
                           __global const real *w0, __global const real *w1,
                           __global const real *w2, __global const real *w3,
                           __global const real16 *y0, __global const real16 *y1,
                           __global const real16 *y2, __global const real16 *y3,
                           __global real16 *dx, int need_dx, int n,
                           __global const int *limit, int chunk_blocks,
                           __global real *pw0, int pw_stride0, __global real *pb0, int pb_stride0,
                           __global real *pw1, int pw_stride1, __global real *pb1, int pb_stride1,
                           __global real *pw2, int pw_stride2, __global real *pb2, int pb_stride2,
                           __global real *pw3, int pw_stride3, __global real *pb3, int pb_stride3)
{
    __local real16 staged[STAGE_VECTORS];
    __global const real *weight[MAX_LAYERS] = {w0, w1, w2, w3};
    __global const real16 *y[MAX_LAYERS] = {y0, y1, y2, y3};
    __global real *partial_w[MAX_LAYERS] = {pw0, pw1, pw2, pw3};
    __global real *partial_b[MAX_LAYERS] = {pb0, pb1, pb2, pb3};
    const int w_stride[MAX_LAYERS] = {pw_stride0, pw_stride1, pw_stride2, pw_stride3};
    const int b_stride[MAX_LAYERS] = {pb_stride0, pb_stride1, pb_stride2, pb_stride3};
    const int chunk = tail_first_group_id(1), nb_begin = chunk * chunk_blocks;
    const int count = clamp(n_blocks(min(n, limit[0])) - nb_begin, 0, chunk_blocks);
    const int last = N_LAYERS - 1;

    /* stage every layer's input and the output's dz */
    UNROLL for (int l = 0; l < N_LAYERS; ++l) {
        __local real16 *in_s = staged + staged_rows_before(l) * chunk_blocks;
        if (l == 0) {
            stage_rows(x, N_INPUT, nb_begin, count, chunk_blocks, in_s);
            stage_rows(extra, layer_in[0] - N_INPUT, nb_begin, count, chunk_blocks,
                       in_s + N_INPUT * chunk_blocks);
        } else {
            stage_rows(y[l - 1], layer_in[l], nb_begin, count, chunk_blocks, in_s);
        }
        stage_ones(layer_in[l], count, chunk_blocks, in_s);
    }
    stage_output_grad(dy, y[last], layer_out[last], layer_act[last], nb_begin, count,
                      chunk_blocks,
                      staged + (staged_rows_before(last) + layer_in[last] + 1) * chunk_blocks);
    barrier(CLK_LOCAL_MEM_FENCE);

    UNROLL for (int l = last; l >= 0; --l) {
        const int I = layer_in[l], O = layer_out[l];
        __local real16 *in_s = staged + staged_rows_before(l) * chunk_blocks;
        __local real16 *dz_s = in_s + (I + 1) * chunk_blocks;
        weight_grad(dz_s, in_s, O, I, count, chunk_blocks,
                    partial_w[l] + chunk * w_stride[l], partial_b[l] + chunk * b_stride[l]);
        if (l > 0) {
            /* dz_{l-1} = (dz_l W_l) * act'_{l-1}(y_{l-1}); y_{l-1} is in_s */
            __local real16 *dz_below = in_s - layer_out[l - 1] * chunk_blocks;
            const int2 range = INPUT_TILES(count, I);
            for (int t = range.x; t < range.y; ++t) {
                real16 acc[DX_BLOCKS][DX_INPUTS];
                const int2 at = input_tile(dz_s, O, count, chunk_blocks, weight[l], I, 0, I,
                                           t, acc);
                UNROLL for (int b = 0; b < DX_BLOCKS; ++b)
                    UNROLL for (int r = 0; r < DX_INPUTS; ++r)
                        if (at.x + b < count && at.y + r < I) {
                            const int s = (at.y + r) * chunk_blocks + at.x + b;
                            dz_below[s] = activation_grad(acc[b][r], in_s[s], layer_act[l - 1]);
                        }
            }
        } else if (need_dx) {
            store_input_grad(dz_s, O, count, chunk_blocks, weight[0], I, 0, N_INPUT, dx,
                             nb_begin, 0);
        }
        barrier(CLK_LOCAL_MEM_FENCE);
    }
}
#endif /* N_LAYERS */
