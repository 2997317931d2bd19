//! The networks `auv-agents` trains, as plain loops over contiguous f32 weights:
//!
//! - [`RecurrentNet`]: PPO's LSTM (PyTorch's layout: gates i, f, g, o; `lstm.weight_ih_l{k}`,
//!   `weight_hh_l{k}`, `bias_ih_l{k}`, `bias_hh_l{k}`) then the `shared` trunk (`trunk.*`, the
//!   logits and the value in one output layer) or `separate` actor and critic (`actor.*`,
//!   `critic.*`), each three tanh layers `l0`, `l1`, `l2` and an output layer `out`; with
//!   `critic-lstm` heads the critic reads its own LSTM (`critic_lstm.*`), whose layers follow
//!   the actor's in the state.
//! - [`FeedForwardNet`]: DQN's Q-network (`q.*`) or TRPO's policy (`pi.*`), the same three
//!   tanh layers without the LSTM.
//!
//! The arithmetic follows libtorch's order where it matters for rounding (the hidden-to-hidden
//! product plus the input product; `f * c + i * g`); probabilities agree with tch's within a
//! few 1e-6 (2.1e-6 at most over 40,000 decisions of the shipped models).

use crate::arch::{Arch, Heads};
use crate::error::Result;
use crate::kernel::{affine, lstm_cell, tanh_in_place};
use crate::weights::Weights;
use auv_schemas::NUM_ACTIONS;

/// A linear layer with its weight stored transposed, `[in][out]`.
pub struct Linear {
    wt: Vec<f32>,
    b: Vec<f32>,
    inp: usize,
    out: usize,
}

impl Linear {
    /// `{prefix}.weight` `[out, inp]` and `{prefix}.bias` `[out]`.
    pub fn load(w: &Weights, prefix: &str, inp: usize, out: usize) -> Result<Self> {
        Self::load_named(
            w,
            &format!("{prefix}.weight"),
            &format!("{prefix}.bias"),
            inp,
            out,
        )
    }

    fn load_named(w: &Weights, weight: &str, bias: &str, inp: usize, out: usize) -> Result<Self> {
        let m = w.take(weight, &[out, inp])?;
        let b = w.take(bias, &[out])?;
        let mut wt = vec![0f32; inp * out];
        for (o, row) in m.chunks_exact(inp).enumerate() {
            for (j, &v) in row.iter().enumerate() {
                wt[j * out + o] = v;
            }
        }
        Ok(Self { wt, b, inp, out })
    }

    /// `y = W x + b` for every row of `x` (`n * inp` values into `n * out`).
    pub fn forward(&self, x: &[f32], y: &mut [f32]) {
        affine(&self.wt, &self.b, self.inp, self.out, x, y);
    }
}

/// `input -> 3 x tanh(width) -> out`.
pub struct Mlp {
    layers: [Linear; 3],
    out: Linear,
    width: usize,
}

impl Mlp {
    pub fn load(w: &Weights, prefix: &str, inp: usize, width: usize, out: usize) -> Result<Self> {
        Ok(Self {
            layers: [
                Linear::load(w, &format!("{prefix}.l0"), inp, width)?,
                Linear::load(w, &format!("{prefix}.l1"), width, width)?,
                Linear::load(w, &format!("{prefix}.l2"), width, width)?,
            ],
            out: Linear::load(w, &format!("{prefix}.out"), width, out)?,
            width,
        })
    }

    /// `y` (`n * out`) from `x` (`n * inp`), with two scratch buffers of `n * width`.
    fn forward(&self, x: &[f32], y: &mut [f32], a: &mut [f32], b: &mut [f32]) {
        self.layers[0].forward(x, a);
        tanh_in_place(a);
        self.layers[1].forward(a, b);
        tanh_in_place(b);
        self.layers[2].forward(b, a);
        tanh_in_place(a);
        self.out.forward(a, y);
    }
}

struct LstmLayer {
    ih: Linear,
    hh: Linear,
}

/// The recurrent actor-critic of PPO checkpoints.
pub struct RecurrentNet {
    lstm: Vec<LstmLayer>,
    /// The critic's own LSTM (`critic-lstm` heads), else empty.
    critic_lstm: Vec<LstmLayer>,
    heads: HeadNets,
    obs_len: usize,
    hidden: usize,
    fc: usize,
}

enum HeadNets {
    Shared(Mlp),
    Separate { actor: Mlp, critic: Mlp },
}

/// The LSTM state of `n` environments and the step's scratch buffers, so that a step
/// allocates nothing.
#[derive(Clone)]
pub struct RecurrentState {
    n: usize,
    layers: usize,
    hidden: usize,
    /// `[layers][n][hidden]` each.
    h: Vec<f32>,
    c: Vec<f32>,
    gates: Vec<f32>,
    gates_hh: Vec<f32>,
    a: Vec<f32>,
    b: Vec<f32>,
    head_out: Vec<f32>,
}

impl RecurrentState {
    pub fn num_envs(&self) -> usize {
        self.n
    }

    /// Zeroes the state of environment `row` (a new episode starts there).
    pub fn reset(&mut self, row: usize) {
        if row >= self.n {
            return;
        }
        let hid = self.hidden;
        for layer in 0..self.layers {
            let at = (layer * self.n + row) * hid;
            self.h[at..at + hid].fill(0.0);
            self.c[at..at + hid].fill(0.0);
        }
    }

    /// The whole state, `h` and `c`, each `[layers][n][hidden]`.
    pub fn hc(&self) -> (&[f32], &[f32]) {
        (&self.h, &self.c)
    }

    /// Copies environment `from`'s state of `src` into row `row` (same layers and width).
    pub fn copy_row(&mut self, row: usize, src: &RecurrentState, from: usize) {
        let hid = self.hidden;
        for layer in 0..self.layers.min(src.layers) {
            let (at, sat) = ((layer * self.n + row) * hid, (layer * src.n + from) * hid);
            self.h[at..at + hid].copy_from_slice(&src.h[sat..sat + hid]);
            self.c[at..at + hid].copy_from_slice(&src.c[sat..sat + hid]);
        }
    }
}

impl LstmLayer {
    fn load(w: &Weights, prefix: &str, k: usize, inp: usize, h: usize) -> Result<Self> {
        Ok(Self {
            ih: Linear::load_named(
                w,
                &format!("{prefix}.weight_ih_l{k}"),
                &format!("{prefix}.bias_ih_l{k}"),
                inp,
                4 * h,
            )?,
            hh: Linear::load_named(
                w,
                &format!("{prefix}.weight_hh_l{k}"),
                &format!("{prefix}.bias_hh_l{k}"),
                h,
                4 * h,
            )?,
        })
    }
}

/// Steps the LSTM `layers` of `n` environments of width `hid` on `obs`. Their state is
/// `(h, c)`, `[layers][n][hid]` each; `(gates, gates_hh)` are scratch of `n * 4 * hid`.
fn lstm_step(
    layers: &[LstmLayer],
    obs: &[f32],
    (n, hid): (usize, usize),
    (h, c): (&mut [f32], &mut [f32]),
    (gates, gates_hh): (&mut [f32], &mut [f32]),
) {
    for (k, layer) in layers.iter().enumerate() {
        let (below, this) = h.split_at_mut(k * n * hid);
        let h_k = &mut this[..n * hid];
        let c_k = &mut c[k * n * hid..(k + 1) * n * hid];
        let input = if k == 0 {
            obs
        } else {
            &below[(k - 1) * n * hid..]
        };
        layer.ih.forward(input, gates);
        layer.hh.forward(h_k, gates_hh);
        // libtorch: gates = linear_hh(h) + linear_ih(x).
        for (g, &ghh) in gates.iter_mut().zip(gates_hh.iter()) {
            *g = ghh + *g;
        }
        lstm_cell(gates, c_k, h_k, hid);
    }
}

impl RecurrentNet {
    pub fn load(arch: &Arch, w: &Weights) -> Result<Self> {
        let (h, fc, n_act) = (arch.lstm_hidden, arch.fc_hidden, NUM_ACTIONS);
        let lstm_of = |prefix: &str| {
            (0..arch.lstm_layers)
                .map(|k| LstmLayer::load(w, prefix, k, if k == 0 { arch.obs_len } else { h }, h))
                .collect::<Result<Vec<_>>>()
        };
        let lstm = lstm_of("lstm")?;
        let critic_lstm = if arch.heads == Heads::CriticLstm {
            lstm_of("critic_lstm")?
        } else {
            Vec::new()
        };
        let heads = match arch.heads {
            Heads::Shared => HeadNets::Shared(Mlp::load(w, "trunk", h, fc, n_act + 1)?),
            Heads::Separate | Heads::Detached | Heads::CriticLstm => HeadNets::Separate {
                actor: Mlp::load(w, "actor", h, fc, n_act)?,
                critic: Mlp::load(w, "critic", h, fc, 1)?,
            },
        };
        Ok(Self {
            lstm,
            critic_lstm,
            heads,
            obs_len: arch.obs_len,
            hidden: h,
            fc,
        })
    }

    pub fn obs_len(&self) -> usize {
        self.obs_len
    }

    /// A zero state for `n` environments.
    pub fn state(&self, n: usize) -> RecurrentState {
        let (h, layers) = (self.hidden, self.lstm.len() + self.critic_lstm.len());
        RecurrentState {
            n,
            layers,
            hidden: h,
            h: vec![0.0; layers * n * h],
            c: vec![0.0; layers * n * h],
            gates: vec![0.0; n * 4 * h],
            gates_hh: vec![0.0; n * 4 * h],
            a: vec![0.0; n * self.fc],
            b: vec![0.0; n * self.fc],
            head_out: vec![0.0; n * (NUM_ACTIONS + 1)],
        }
    }

    /// One step of `state.num_envs()` environments: `obs` (`n * obs_len`, already normalised)
    /// in, the logits (`n * 6`) and, if asked, the values (`n`) out; the state moves on.
    pub fn step(
        &self,
        obs: &[f32],
        state: &mut RecurrentState,
        logits: &mut [f32],
        values: Option<&mut [f32]>,
    ) {
        let (n, hid) = (state.n, self.hidden);
        let obs = &obs[..n * self.obs_len];
        let RecurrentState {
            h,
            c,
            gates,
            gates_hh,
            a,
            b,
            head_out,
            ..
        } = state;
        // The actor's layers, then the critic's: its state moves on even when no value is
        // asked for, so a later step that asks reads the state the critic was trained with.
        let split = self.lstm.len() * n * hid;
        let (h_actor, h_critic) = h.split_at_mut(split);
        let (c_actor, c_critic) = c.split_at_mut(split);
        lstm_step(
            &self.lstm,
            obs,
            (n, hid),
            (h_actor, c_actor),
            (gates, gates_hh),
        );
        lstm_step(
            &self.critic_lstm,
            obs,
            (n, hid),
            (h_critic, c_critic),
            (gates, gates_hh),
        );
        let top = &h_actor[(self.lstm.len() - 1) * n * hid..];
        let critic_top = match self.critic_lstm.len() {
            0 => top,
            k => &h_critic[(k - 1) * n * hid..],
        };
        match &self.heads {
            HeadNets::Shared(trunk) => {
                let out = &mut head_out[..n * (NUM_ACTIONS + 1)];
                trunk.forward(top, out, a, b);
                for (row, y) in out.chunks_exact(NUM_ACTIONS + 1).enumerate() {
                    logits[row * NUM_ACTIONS..(row + 1) * NUM_ACTIONS]
                        .copy_from_slice(&y[..NUM_ACTIONS]);
                }
                if let Some(v) = values {
                    for (v, y) in v.iter_mut().zip(out.chunks_exact(NUM_ACTIONS + 1)) {
                        *v = y[NUM_ACTIONS];
                    }
                }
            }
            HeadNets::Separate { actor, critic } => {
                actor.forward(top, &mut logits[..n * NUM_ACTIONS], a, b);
                if let Some(v) = values {
                    critic.forward(critic_top, &mut v[..n], a, b);
                }
            }
        }
    }
}

/// DQN's Q-network or TRPO's policy: observation to six outputs.
pub struct FeedForwardNet {
    mlp: Mlp,
    obs_len: usize,
}

/// Scratch buffers of a [`FeedForwardNet`] for `n` rows.
pub struct FeedForwardScratch {
    a: Vec<f32>,
    b: Vec<f32>,
}

impl FeedForwardNet {
    /// The network under `prefix` (`q` for DQN, `pi` for TRPO).
    pub fn load(arch: &Arch, w: &Weights, prefix: &str) -> Result<Self> {
        Ok(Self {
            mlp: Mlp::load(w, prefix, arch.obs_len, arch.fc_hidden, NUM_ACTIONS)?,
            obs_len: arch.obs_len,
        })
    }

    pub fn obs_len(&self) -> usize {
        self.obs_len
    }

    pub fn scratch(&self, n: usize) -> FeedForwardScratch {
        FeedForwardScratch {
            a: vec![0.0; n * self.mlp.width],
            b: vec![0.0; n * self.mlp.width],
        }
    }

    /// The six outputs of each of the `n` rows of `obs` into `out` (`n * 6`); `scratch` must
    /// be for at least `n` rows.
    pub fn forward(
        &self,
        obs: &[f32],
        n: usize,
        scratch: &mut FeedForwardScratch,
        out: &mut [f32],
    ) {
        let w = self.mlp.width;
        self.mlp.forward(
            &obs[..n * self.obs_len],
            &mut out[..n * NUM_ACTIONS],
            &mut scratch.a[..n * w],
            &mut scratch.b[..n * w],
        );
    }
}
