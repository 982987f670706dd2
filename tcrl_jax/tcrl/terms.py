"""The TCRL terms (paper Eq. 2 and 3), each a short pure function.

    J_TCRL = J_src − η · L_MMD · J_unauth − λ · KL(π_θ ‖ π_auth)   (to maximize)
    L_MMD  = min(α, β · MMD(z_src, z_unauth))

The paper prints `+ λ·KL`; its text says the term keeps the policy close to π_auth,
so here it is subtracted from the objective (minimized). See docs/method.md for this
and the other readings, each a switch of `TCRLConfig`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _squared_distances(x: jax.Array) -> jax.Array:
    """Pairwise squared distances of the rows of `x` by the Gram matrix
    (|a|² + |b|² − 2a·b, clipped at 0): an [n, n] matmul instead of an [n, n, d]
    difference tensor, which at n = 8,192 would not fit in memory."""
    squared_norms = jnp.sum(x * x, axis=-1)
    gram = x @ x.T
    return jnp.maximum(squared_norms[:, None] + squared_norms[None, :] - 2 * gram, 0.0)


def mmd(source: jax.Array, target: jax.Array, num_kernels: int = 5,
        kernel_mul: float = 2.0) -> jax.Array:
    """Biased (V-statistic) MMD² between feature batches [n, d] and [m, d] with a sum
    of Gaussian kernels exp(−d²/b), bandwidths b = m̄·kernel_mul^(k − num_kernels//2)
    where m̄ is the mean pairwise squared distance over both batches (diagonal
    excluded), without gradient, as in Non-Transferable Learning.
    `num_kernels=1` is the single-kernel form with b = m̄."""
    joint = jnp.concatenate([source, target], axis=0)
    d2 = _squared_distances(joint)
    n = joint.shape[0]
    bandwidth = jax.lax.stop_gradient(d2.sum() / (n * n - n))
    bandwidth = jnp.maximum(bandwidth, 1e-12)
    # A Python sum of one exp per bandwidth: measured on CPU it is 5x (n = 256) to
    # 500x (n = 2,048, gradient) faster than stacking the kernels on a new axis.
    kernels = sum(jnp.exp(-d2 / (bandwidth * kernel_mul ** float(e)))
                  for e in range(-(num_kernels // 2), num_kernels - num_kernels // 2))
    n_source = source.shape[0]
    k_ss = kernels[:n_source, :n_source].mean()
    k_tt = kernels[n_source:, n_source:].mean()
    k_st = kernels[:n_source, n_source:].mean()
    return k_ss + k_tt - 2 * k_st


def mmd_loss(mmd_value: jax.Array, alpha: float, beta: float) -> jax.Array:
    """L_MMD = min(α, β · MMD) (Eq. 3)."""
    return jnp.minimum(alpha, beta * mmd_value)


def gaussian_kl(mean_p: jax.Array, log_std_p: jax.Array, mean_q: jax.Array,
                log_std_q: jax.Array) -> jax.Array:
    """KL(p ‖ q) of diagonal Gaussians, summed over the action dimensions."""
    var_p, var_q = jnp.exp(2 * log_std_p), jnp.exp(2 * log_std_q)
    return jnp.sum(log_std_q - log_std_p + (var_p + (mean_p - mean_q) ** 2) / (2 * var_q) - 0.5,
                   axis=-1)


def categorical_kl(logits_p: jax.Array, logits_q: jax.Array) -> jax.Array:
    """KL(p ‖ q) of categorical distributions given by logits, over the last axis
    (the DQN form of the KL term: the softmax policies of two Q-functions)."""
    log_p = jax.nn.log_softmax(logits_p, axis=-1)
    log_q = jax.nn.log_softmax(logits_q, axis=-1)
    return jnp.sum(jnp.exp(log_p) * (log_p - log_q), axis=-1)


def tcrl_objective(source_objective: jax.Array, unauthorized_objective: jax.Array,
                   l_mmd: jax.Array, kl: jax.Array, eta: float, lam: float,
                   mmd_weight_gradient: bool = False, mmd_bonus: float = 1.0,
                   kl_sign: float = -1.0) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Eq. 2, to maximize: J_src − η·L_MMD·J_unauth + kl_sign·λ·KL + mmd_bonus·L_MMD.

    - `mmd_weight_gradient=False` uses L_MMD as a weight only (no gradient through the
      product); True lets the product's gradient reach the features (the literal Eq. 2).
    - `mmd_bonus` > 0 maximizes L_MMD itself: the text's "−L_MMD could increase the
      distribution distance"; 0 removes it.
    - `kl_sign=-1` keeps π_θ close to π_auth (the text); +1 is the printed sign.
    Returns (objective, its terms).
    """
    weight = l_mmd if mmd_weight_gradient else jax.lax.stop_gradient(l_mmd)
    reverse = eta * weight * unauthorized_objective
    terms = {"source_objective": source_objective, "reverse_term": reverse,
             "kl_term": lam * kl, "mmd_term": mmd_bonus * l_mmd}
    objective = source_objective - reverse + kl_sign * lam * kl + mmd_bonus * l_mmd
    return objective, terms
