"""SLAC's networks (Lee et al. 2020, App. B "Network Architectures"), as Flax modules with their own parameters.

Shapes (B batch, T time steps, S = cfg.slac_image_size, b = cfg.slac_base_depth, F = 8 b, A action dim):
    Encoder         float (..., S, S, 3) in [0, 1] -> (..., F)   convs b 5x5, 2b 3x3, 4b 3x3, 8b 3x3 (stride 2, SAME),
                                                                 8b (S/16)x(S/16) (VALID: 4x4 at S = 64); leaky ReLU
    Decoder         (..., d1 + d2) -> mean (..., S, S, 3)         transposed convs 8b (S/16)x(S/16) (stride 1, VALID),
                                                                 4b, 2b, b 3x3 and 3 5x5 (stride 2, SAME); leaky ReLU
                                                                 between, the last linear (the Gaussian's mean)
    GaussianMLP     inputs (..., *) -> (mean, std) (..., out)    two Dense of 256 + leaky ReLU; mean linear, std
                                                                 softplus (the paper's "Gaussian layer")
    SequenceActor   (B, L, F), (B, L - 1, A) -> mean, log_std    two Dense of 256 + ReLU on the flattened features
                                                                 and actions; tanh-squashed Gaussian (SAC)
    critic          networks.DoubleQ: two Q heads [z, a] -> 256 -> 256 -> 1

The paper: "The networks for p(z2_1|z1_1), p(z1_{t+1}|z2_t, a_t), p(z2_{t+1}|z1_{t+1}, z2_t, a_t) and
p(r_t|z_t, a_t, z_{t+1}) consist of two fully connected layers, each with 256 hidden units, and a Gaussian output
layer"; q(z1_1|x_1) and q(z1_{t+1}|x_{t+1}, z2_t, a_t) are the same on the encoder's features; q of z2 IS the
prior's network (shared). Kernels: Glorot uniform (the authors' TensorFlow default), biases zero. The encoder's and
decoder's convolutions compute in cfg.conv_dtype (float32 by default; bfloat16 with --conv-dtype bfloat16), their
parameters and outputs float32.
"""
from __future__ import annotations

import functools
from typing import Any, NamedTuple

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

from ambs_jax.config import LearnerConfig
from ambs_jax.networks import MLP, DoubleQ

glorot = nn.initializers.xavier_uniform()
STD_FLOOR = 1e-5  # added to softplus: a std never reaches 0


class GaussianMLP(nn.Module):
    """Diagonal Gaussian of `out_dim` from the concatenated inputs: two Dense(hidden) + leaky ReLU, then a linear
    mean and a softplus std."""

    out_dim: int
    hidden_dim: int = 256
    slope: float = 0.2

    @nn.compact
    def __call__(self, *xs):
        x = jnp.concatenate(xs, axis=-1)
        for i in range(2):
            x = nn.leaky_relu(nn.Dense(self.hidden_dim, kernel_init=glorot, name=f"Dense_{i}")(x), self.slope)
        mean = nn.Dense(self.out_dim, kernel_init=glorot, name="mean")(x)
        std = nn.softplus(nn.Dense(self.out_dim, kernel_init=glorot, name="std")(x)) + STD_FLOOR
        return mean, std


def _conv_params(module: nn.Module, in_features: int):
    """nn.Conv's / nn.ConvTranspose's float32 parameters, declared in `module` (with `size` and `features`): "kernel"
    (size, size, in_features, features), Glorot uniform, and "bias" (features,), zeros."""
    k = module.size
    kernel = module.param("kernel", glorot, (k, k, in_features, module.features), jnp.float32)
    return kernel, module.param("bias", nn.initializers.zeros_init(), (module.features,), jnp.float32)


class WholeInputConv(nn.Module):
    """A VALID convolution whose k x k kernel covers its whole k x k input, (N, k, k, C) -> (N, 1, 1, F), computed as
    the one matmul it is. Parameters as nn.Conv's ("kernel" (k, k, C, F), "bias" (F,)), so a module named as the
    Conv it replaces keeps that Conv's parameters, their initial values and checkpoints. As a convolution, XLA
    pads its gradient with respect to the input to (2k - 1)^2 and convolves the whole padded window."""

    features: int
    size: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        chex.assert_shape(x, (None, self.size, self.size, None))
        kernel, bias = _conv_params(self, x.shape[-1])
        y = jnp.einsum("nijc,ijcf->nf", x.astype(self.dtype), kernel.astype(self.dtype)) + bias.astype(self.dtype)
        return y[:, None, None, :]


class PointConvTranspose(nn.Module):
    """A VALID transposed convolution of a 1 x 1 input, (N, 1, 1, C) -> (N, k, k, F): out[i, j] = x . kernel[k - 1 - i,
    k - 1 - j] + bias (nn.ConvTranspose's spatially flipped kernel, transpose_kernel=False), computed as the one
    matmul it is. Parameters as nn.ConvTranspose's; as a convolution XLA would pad the 1 x 1 input to (2k - 1)^2."""

    features: int
    size: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        chex.assert_shape(x, (None, 1, 1, None))
        kernel, bias = _conv_params(self, x.shape[-1])
        flipped = kernel[::-1, ::-1].astype(self.dtype)
        return jnp.einsum("nc,ijcf->nijf", x[:, 0, 0].astype(self.dtype), flipped) + bias.astype(self.dtype)


_NHWC = ("NHWC", "HWIO", "NHWC")


def _adjoint_kernel(kernel):
    """Flip (k, k, I, O) spatially and swap I and O: the kernel of the strided convolution whose input gradient a
    transposed convolution (transpose_kernel=False) with `kernel` is. Its own inverse."""
    return jnp.swapaxes(kernel[::-1, ::-1], 2, 3)


def _strided_conv(u, w):
    return lax.conv_general_dilated(u, w, (2, 2), "SAME", dimension_numbers=_NHWC)


@jax.custom_vjp
def conv_transpose_same(x, kernel):
    """nn.ConvTranspose's convolution (SAME, stride 2, transpose_kernel=False, NHWC; (N, n, n, I) -> (N, 2n, 2n, O)),
    the same forward computation, with its gradients written as those of the strided convolution it is
    the adjoint of. Autodiff's kernel gradient of the transposed convolution is a convolution of the stride-dilated
    input with the output's gradient, a window as large as the output; XLA's GPU backend runs that as a plain
    convolution, which cuDNN computes by FFT. Here it is the kernel gradient of a strided convolution (its window the
    kernel), the form XLA hands cuDNN as a backward-filter convolution. Kernels of 3 or more: there conv_transpose's
    SAME padding is the strided SAME convolution's adjoint (tests/test_slac.py checks it). The forward's kernel is
    `backward_data_kernel(kernel)`: the same values, in the form XLA hands cuDNN as a backward-data convolution."""
    return lax.conv_transpose(x, backward_data_kernel(kernel), (2, 2), "SAME", dimension_numbers=_NHWC,
                              transpose_kernel=False)


def backward_data_kernel(kernel):
    """`kernel`, spatially reversed twice with an optimization barrier between (so XLA cannot cancel the two).
    XLA's GPU backend runs an input-dilated convolution as cuDNN's backward-data convolution, which skips the
    dilation's zeros, only when its kernel is a reverse op. Otherwise it runs a forward convolution over the
    zero-stuffed input, 4x the multiplications at stride 2. lax.conv_transpose with transpose_kernel=False passes
    the kernel as it is, so the decoder's four transposed convolutions ran that way. The last one, with 3 output
    channels, was probably the SLAC profile's costliest kernel (a 0.5 ms forward convolution)."""
    return lax.rev(lax.optimization_barrier(lax.rev(kernel, (0, 1))), (0, 1))


def _conv_transpose_fwd(x, kernel):
    return conv_transpose_same(x, kernel), (x, kernel)


def _conv_transpose_bwd(res, dy):
    """y = C_w^T x with C_w(u) = strided_conv(u, w), w = adjoint(kernel): dx = C_w(dy), and d<dy, C_w^T x>/dw =
    d<C_w(dy), x>/dw, the strided convolution's own kernel gradient with cotangent x."""
    x, kernel = res
    dx, pull = jax.vjp(lambda w: _strided_conv(dy, w), _adjoint_kernel(kernel))
    return dx, _adjoint_kernel(pull(x)[0])


conv_transpose_same.defvjp(_conv_transpose_fwd, _conv_transpose_bwd)


class StridedConvTranspose(nn.Module):
    """nn.ConvTranspose(features, (size, size), strides=(2, 2), padding="SAME"): the
    same parameters (names, shapes, Glorot kernel and zero bias), the same forward, gradients by
    `conv_transpose_same` (equal to autodiff's to float rounding)."""

    features: int
    size: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        chex.assert_rank(x, 4)
        if self.size < 3:  # where the adjoint's SAME padding is conv_transpose's (checked)
            raise ValueError(f"StridedConvTranspose: stride 2 with kernels of 3 or more only, got size {self.size}")
        kernel, bias = _conv_params(self, x.shape[-1])
        y = conv_transpose_same(x.astype(self.dtype), kernel.astype(self.dtype))
        return y + bias.astype(self.dtype)


class Encoder(nn.Module):
    """Frames (..., S, S, 3) float in [0, 1] -> float32 features (..., 8 base_depth). `dtype` is the convolutions'
    compute dtype (LearnerConfig.conv_dtype); parameters and the output stay float32."""

    base_depth: int = 32
    image_size: int = 64
    slope: float = 0.2
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        s, b = self.image_size, self.base_depth
        chex.assert_shape(x, (..., s, s, 3))
        lead = x.shape[:-3]
        x = x.reshape((-1, s, s, 3)).astype(self.dtype)
        conv = functools.partial(nn.Conv, kernel_init=glorot, dtype=self.dtype, param_dtype=jnp.float32)
        for feats, k in ((b, 5), (2 * b, 3), (4 * b, 3), (8 * b, 3)):
            x = nn.leaky_relu(conv(feats, (k, k), strides=(2, 2), padding="SAME")(x), self.slope)
        last = s // 16
        x = nn.leaky_relu(WholeInputConv(8 * b, last, self.dtype, name="Conv_4")(x), self.slope)
        chex.assert_shape(x, (None, 1, 1, 8 * b))
        return x.reshape(lead + (8 * b,)).astype(jnp.float32)


class Decoder(nn.Module):
    """Latent (..., d) -> the float32 mean of p(x_t | z_t), (..., S, S, 3); `dtype` as the Encoder's."""

    base_depth: int = 32
    image_size: int = 64
    slope: float = 0.2
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, z):
        s, b = self.image_size, self.base_depth
        lead = z.shape[:-1]
        x = z.reshape((-1, 1, 1, z.shape[-1])).astype(self.dtype)
        first = s // 16
        x = nn.leaky_relu(PointConvTranspose(8 * b, first, self.dtype, name="ConvTranspose_0")(x), self.slope)
        for i, feats in enumerate((4 * b, 2 * b, b), start=1):  # named as the nn.ConvTranspose layers they were
            x = nn.leaky_relu(StridedConvTranspose(feats, 3, self.dtype, name=f"ConvTranspose_{i}")(x), self.slope)
        x = StridedConvTranspose(3, 5, self.dtype, name="ConvTranspose_4")(x)
        chex.assert_shape(x, (None, s, s, 3))
        return x.reshape(lead + (s, s, 3)).astype(jnp.float32)


class SequenceActor(nn.Module):
    """pi(a | x_{t-L+1:t}, a_{t-L+1:t-1}): the L frames' features and the L - 1 actions, flattened, through two
    Dense + ReLU -> (mean, log_std) of the pre-tanh Gaussian, log_std mapped onto [log_std_min, log_std_max]."""

    action_dim: int
    hidden_dim: int = 256
    log_std_min: float = -10.0
    log_std_max: float = 2.0

    @nn.compact
    def __call__(self, features, actions):
        chex.assert_rank([features, actions], 3)
        chex.assert_equal(actions.shape[1], features.shape[1] - 1)
        b = features.shape[0]
        x = jnp.concatenate([features.reshape(b, -1), actions.reshape(b, -1)], axis=-1)
        out = MLP((self.hidden_dim, self.hidden_dim), 2 * self.action_dim, name="mlp")(x)
        mean, raw = jnp.split(out, 2, axis=-1)
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (jnp.tanh(raw) + 1.0)
        return mean, log_std


class Networks(NamedTuple):
    """SLAC's modules (structure only). The latent model's parameters are `TrainState.model[name]` for the first
    eight names (MODEL_PARTS); the actor's and critic's are their own."""

    encoder: nn.Module
    decoder: nn.Module
    q_z1_first: nn.Module  # q(z1_1 | x_1)
    q_z1: nn.Module  # q(z1_{t+1} | x_{t+1}, z2_t, a_t)
    p_z2_first: nn.Module  # p(z2_1 | z1_1) = q(z2_1 | z1_1)
    p_z1: nn.Module  # p(z1_{t+1} | z2_t, a_t)
    p_z2: nn.Module  # p(z2_{t+1} | z1_{t+1}, z2_t, a_t) = q(z2_{t+1} | ...)
    reward: nn.Module  # p(r_t | z_t, a_t, z_{t+1})
    actor: nn.Module
    critic: nn.Module


MODEL_PARTS = Networks._fields[:8]


def make_networks(cfg: LearnerConfig, action_dim: int) -> Networks:
    d1, d2, h, slope = cfg.slac_latent1_dim, cfg.slac_latent2_dim, cfg.slac_model_hidden_dim, cfg.slac_leaky_slope
    gauss = lambda out: GaussianMLP(out, h, slope)  # noqa: E731
    return Networks(
        encoder=Encoder(cfg.slac_base_depth, cfg.slac_image_size, slope, jnp.dtype(cfg.conv_dtype)),
        decoder=Decoder(cfg.slac_base_depth, cfg.slac_image_size, slope, jnp.dtype(cfg.conv_dtype)),
        q_z1_first=gauss(d1), q_z1=gauss(d1), p_z2_first=gauss(d2), p_z1=gauss(d1), p_z2=gauss(d2),
        reward=gauss(1),
        actor=SequenceActor(action_dim, cfg.hidden_dim, cfg.actor_log_std_min, cfg.actor_log_std_max),
        critic=DoubleQ(cfg.hidden_dim),
    )
