"""Per-sample critic weights w for every method, and their auxiliary losses.

Each weight formula is a small pure function over batch arrays (the
formulas of *Foresight Distribution Adjustment for Off-policy Reinforcement
Learning* and of the baselines it compares with; docs/methods.md has each as
implemented). :func:`foda_jax.train.compute_weights` multiplies the
factors of the learners compiled in, each through :func:`select` by its
traced 0/1 coefficient of :class:`foda_jax.config.Hyper` (``omega_on``,
``lr_on``, ``remert_on``, ``remern_on``; FoDA's factor is 1 where
``inv_eta0`` = 0):

    sac    w = 1
    lfiw   w = omega
    foda   w = omega * f,   f = max(0, 1 + eta * Delta)   (or the code's form)
    foda-c w = omega * f with Delta = C_t alone (ablation)
    foda-v w = omega * f with Delta = (1 - term) V(s') - V(s0) alone (ablation)
    foda-lr w = omega * f_lr, f_lr = max(0, 1 + L), L the prefix log-ratio
    remert w = omega * tau_temporal
    remern w = omega * e_err
    per    w = importance correction of prioritized sampling

The functions here stop no gradient themselves. The caller does: the
critic's weight ``w`` is ``stop_gradient``-ed after the product, and so are
the discriminator's logits and the value net's V(s'), V(s0) that feed it;
:func:`discriminator_loss` is differentiated (the discriminator's loss),
:func:`value_target` reads the value net's Polyak target, and the error
net's loss stops the gradient of :func:`errnet_target`.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

Array = jax.Array


# --- LFIW ------------------------------------------------------------------
def omega(logits: Array, temp: Array) -> Array:
    """LFIW on-policy weight, self-normalised over the batch.

    logits [N] are the discriminator's f(s,a); omega_i = sigmoid(f_i/T) /
    mean_j sigmoid(f_j/T). Returns float32 [N] with mean 1. Computed in log
    space (log-sigmoid, then a log-mean-exp over the batch) so it stays
    finite where every sigmoid(f_j/T) underflows to 0 in float32 (f/T below
    about -104), which the plain ratio turns into 0/0.
    """
    log_p = jax.nn.log_sigmoid(logits / temp)
    log_mean = jax.nn.logsumexp(log_p) - jnp.log(jnp.asarray(log_p.shape[0], log_p.dtype))
    return jnp.exp(log_p - log_mean)


def discriminator_loss(fast_logits: Array, slow_logits: Array):
    """BCE: fast-buffer samples label 1, slow-buffer samples label 0.

    Returns (loss, accuracy) with accuracy the fraction classified right at 0.
    """
    loss = 0.5 * (jnp.mean(optax.sigmoid_binary_cross_entropy(fast_logits, jnp.ones_like(fast_logits)))
                  + jnp.mean(optax.sigmoid_binary_cross_entropy(slow_logits, jnp.zeros_like(slow_logits))))
    acc = 0.5 * (jnp.mean(fast_logits > 0) + jnp.mean(slow_logits <= 0))
    return loss, acc


# --- FoDA ------------------------------------------------------------------
def foda_delta(ret: Array, terminated: Array, v_next: Array, v_s0: Array,
               c: Array = 1.0, v: Array = 1.0) -> Array:
    """Delta_i = c C_i + v ((1 - term_i) V(s'_i) - V(s0_i)), [N].

    ret [N] is C_i, the return so far of the episode up to t; terminated [N]
    (bool) marks true terminals, which drop V(s'); v_next, v_s0 [N] are
    V(s'_i) and V(s0_i). With c = v = 1 this is the paper's Delta
    (Algorithm 1): the telescoped sum of advantages r_j + V(s_{j+1}) - V(s_j)
    along the episode up to t. The scalar coefficients c (of C_t) and v (of
    the value part) select the ablations: v = 0 is foda-c, c = 0 foda-v.

    Written as ``c*C + v*(1-term)*V(s') - v*V(s0)``, evaluated left to right, so
    that with c = v = 1 every product is exact and the result is bit-for-bit
    ``C + (1-term)*V(s') - V(s0)``.
    """
    return c * ret + v * (1.0 - terminated.astype(jnp.float32)) * v_next - v * v_s0


def foda_factor_paper(delta: Array, inv_eta0: Array):
    """Paper normalisation: eta = 1/(eta0 mean|Delta| + 1e-8), f = max(0, 1 + eta Delta).

    Written with inv_eta0 = 1/eta0 so that inv_eta0 = 0 (eta0 = inf) gives
    eta = 0 and f = 1 exactly. Returns (f [N], eta []).
    """
    eta = inv_eta0 / (jnp.mean(jnp.abs(delta)) + 1e-8 * inv_eta0)
    eta = jnp.where(inv_eta0 > 0, eta, 0.0)
    return jnp.maximum(0.0, 1.0 + eta * delta), eta


def foda_factor_code(delta: Array, inv_eta0: Array):
    """The authors' code: A = max(Delta, 0), f = 1 + eta0 A / (sum_j A_j + 1e-5).

    inv_eta0 = 0 switches it off (f = 1). Returns (f [N], eta0 / (sum A + 1e-5)).
    """
    adv = jnp.maximum(delta, 0.0)
    eta0 = jnp.where(inv_eta0 > 0, 1.0 / jnp.where(inv_eta0 > 0, inv_eta0, 1.0), 0.0)
    eta = eta0 / (jnp.sum(adv) + 1e-5)
    return 1.0 + eta * adv, eta


def factor_stats(f: Array, delta: Array, t: Array) -> dict:
    """What FoDA's factor does to a batch: f [N], Delta [N], episode step t [N].

    Returns scalars: the 10/50/90% quantiles of f, the fraction of f < 1
    (down-weighted) and of Delta < 0, and the Pearson correlation of f with
    t (positive: late-episode transitions are up-weighted; 0 when f is
    constant).
    """
    q = jnp.quantile(f, jnp.asarray([0.1, 0.5, 0.9], f.dtype))
    tf = t.astype(f.dtype)
    fc, tc = f - jnp.mean(f), tf - jnp.mean(tf)
    denom = jnp.sqrt(jnp.mean(fc**2) * jnp.mean(tc**2))
    corr = jnp.where(denom > 0, jnp.mean(fc * tc) / jnp.where(denom > 0, denom, 1.0), 0.0)
    return dict(f_q10=q[0], f_median=q[1], f_q90=q[2], f_below1=jnp.mean(f < 1.0),
                delta_neg=jnp.mean(delta < 0.0), f_t_corr=corr)


def value_target(reward: Array, terminated: Array, v_targ_next: Array, gamma: float) -> Array:
    """TD(0) target of FoDA's value net: r + gamma (1 - term) V_targ(s'), [N]."""
    return reward + gamma * (1.0 - terminated.astype(jnp.float32)) * v_targ_next


# --- ReMERT ----------------------------------------------------------------
def remert_tau(h: Array, k: Array, b: Array, lo: Array, hi: Array) -> Array:
    """Temporal weight: x = 1 - h / max_j h_j, tau = clip(k x + b, lo, hi) / mean.

    h [N] are steps to the episode end (0 at the last step). Returns [N], mean 1.
    """
    x = 1.0 - h / jnp.maximum(jnp.max(h), 1.0)
    tau = jnp.clip(k * x + b, lo, hi)
    return tau / jnp.mean(tau)


# --- ReMERN ----------------------------------------------------------------
def errnet_target(abs_td: Array, terminated: Array, err_targ_next: Array, gamma: float) -> Array:
    """DisCor error target |Q(s,a) - y| + gamma (1 - term) Delta_targ(s', pi(s')), [N]."""
    return abs_td + gamma * (1.0 - terminated.astype(jnp.float32)) * err_targ_next


def remern_weight(terminated: Array, err_targ_next: Array, gamma: float, temp: Array) -> Array:
    """e_i = N softmax_i(-gamma (1 - term_i) Delta_targ(s'_i, pi(s'_i)) / temp), [N]."""
    logits = -gamma * (1.0 - terminated.astype(jnp.float32)) * err_targ_next / temp
    return logits.shape[0] * jax.nn.softmax(logits)


# --- PER -------------------------------------------------------------------
def per_weight(prob: Array, buffer_size: Array, beta: Array) -> Array:
    """Importance correction (size * P(i))^-beta, normalised by its batch max, [N]."""
    w = (buffer_size * prob) ** (-beta)
    return w / jnp.max(w)


# --- foda-lr ---------------------------------------------------------------
def logratio_factor(prefix: Array) -> Array:
    """foda-lr's factor f = max(0, 1 + L) of prefix log-ratios L [N] (foda_jax.experimental.logratio), [N].

    1 + L is the first-order term of the per-decision importance weight
    prod_{j<=t} pi_new(a_j|s_j) / pi_old(a_j|s_j) of the sample's episode
    prefix; L = 0 (no policy change, or a slot written since the last
    refresh) gives f = 1 exactly.
    """
    return jnp.maximum(0.0, 1.0 + prefix)


def logratio_stats(f: Array, prefix: Array, t: Array) -> dict:
    """:func:`factor_stats` of foda-lr's f [N], L [N] and step t [N], named ``lr_*``:
    lr_f_q10/median/q90, lr_f_below1, lr_L_neg (fraction L < 0), lr_f_t_corr;
    and lr_L_absmean, the batch mean of |L|."""
    out = {"lr_" + k.replace("delta_neg", "L_neg"): v for k, v in factor_stats(f, prefix, t).items()}
    out["lr_L_absmean"] = jnp.mean(jnp.abs(prefix))
    return out


# --- combination ---------------------------------------------------------
def select(on: Array, factor: Array) -> Array:
    """factor where on == 1, ones where on == 0 (``on`` is a traced 0/1 scalar)."""
    return jnp.where(on > 0, factor, jnp.ones_like(factor))


def effective_sample_size(w: Array) -> Array:
    """(sum w)^2 / sum w^2 / N, in (0, 1]; 1 for uniform weights."""
    return jnp.sum(w) ** 2 / (jnp.sum(w**2) + 1e-12) / w.shape[0]
