//! The recurrent actor-critic: one LSTM, then three tanh layers, then the six action logits and
//! the value. Three layouts ([`Heads`]):
//!
//! - `shared` (the paper presets): the paper's network as drawn, LSTM, three tanh layers, one
//!   output layer of six logits plus the value. Half the kernels of `separate`, which matters
//!   because per-op overhead, not arithmetic, bounds the update at this size.
//! - `separate` (`cpm-lstm-ppo+`): three tanh layers each for the actor and the critic, so the
//!   value loss cannot pull on the policy features.
//! - `detached`: `separate`'s weights, with the critic reading the LSTM's output through a
//!   stopped gradient, so only the policy's loss shapes the LSTM (sb3-contrib's `shared_lstm`).
//! - `critic-lstm`: `separate`, and the critic reads the observations through an LSTM of its own
//!   (`critic_lstm.*`, sb3-contrib's default). The state holds both LSTMs' layers, the actor's
//!   first, so it is reset, stored and restored like one LSTM's of twice the layers.

use tch::nn::{self, Module, RNN};
use tch::{Kind, Tensor};

/// Logit given to masked actions: `exp` underflows to exactly 0 in f32 and, unlike `-inf`,
/// `0 * logit` in the entropy stays finite.
pub const MASKED_LOGIT: f64 = -1e8;

pub use auv_policy::config::Heads;

enum HeadNets {
    Shared(nn::Sequential),
    Separate {
        actor: nn::Sequential,
        critic: nn::Sequential,
        /// The critic reads the LSTM's output without a gradient into it.
        detached: bool,
    },
}

pub struct Net {
    lstm: nn::LSTM,
    /// The critic's own LSTM (`critic-lstm` heads).
    critic_lstm: Option<nn::LSTM>,
    heads: HeadNets,
    /// The layers of the state: the actor's LSTM's, then the critic's if it has its own.
    pub layers: i64,
    pub hidden: i64,
}

/// (h, c), each `[layers, batch, hidden]`.
pub type State = nn::LSTMState;

/// `input -> 3 x tanh(width) -> out`, orthogonal init (gain sqrt 2, `out_gain` on the last layer).
pub fn mlp(p: nn::Path, input: i64, width: i64, out: i64, out_gain: f64) -> nn::Sequential {
    let cfg = |gain: f64| nn::LinearConfig {
        ws_init: nn::Init::Orthogonal { gain },
        bs_init: Some(nn::Init::Const(0.0)),
        bias: true,
    };
    let g = 2f64.sqrt();
    nn::seq()
        .add(nn::linear(&p / "l0", input, width, cfg(g)))
        .add_fn(|x| x.tanh())
        .add(nn::linear(&p / "l1", width, width, cfg(g)))
        .add_fn(|x| x.tanh())
        .add(nn::linear(&p / "l2", width, width, cfg(g)))
        .add_fn(|x| x.tanh())
        .add(nn::linear(&p / "out", width, out, cfg(out_gain)))
}

impl Net {
    pub fn new(
        p: &nn::Path,
        obs_len: i64,
        lstm_hidden: i64,
        lstm_layers: i64,
        fc_hidden: i64,
        heads: Heads,
    ) -> Self {
        let rnn_cfg = nn::RNNConfig {
            num_layers: lstm_layers,
            batch_first: true,
            ..Default::default()
        };
        let lstm = nn::lstm(p / "lstm", obs_len, lstm_hidden, rnn_cfg);
        let n_act = auv_schemas::NUM_ACTIONS as i64;
        let head_nets = match heads {
            Heads::Separate | Heads::Detached | Heads::CriticLstm => HeadNets::Separate {
                // Small initial logits: a near-uniform policy to start (CleanRL's 0.01 gain).
                actor: mlp(p / "actor", lstm_hidden, fc_hidden, n_act, 0.01),
                critic: mlp(p / "critic", lstm_hidden, fc_hidden, 1, 1.0),
                detached: heads == Heads::Detached,
            },
            Heads::Shared => {
                let net = mlp(p / "trunk", lstm_hidden, fc_hidden, n_act + 1, 1.0);
                // The same start as `separate`: logit rows at gain 0.01, the value row at 1.
                let out = p.sub("trunk").sub("out");
                tch::no_grad(|| {
                    if let Some(w) = out.get("weight") {
                        let _ = w.narrow(0, 0, n_act).g_mul_scalar_(0.01);
                    }
                });
                HeadNets::Shared(net)
            }
        };
        // Made after the heads, so the other layouts draw their initial weights as before.
        let critic_lstm = (heads == Heads::CriticLstm)
            .then(|| nn::lstm(p / "critic_lstm", obs_len, lstm_hidden, rnn_cfg));
        Self {
            lstm,
            critic_lstm,
            heads: head_nets,
            layers: heads.state_layers(lstm_layers as usize) as i64,
            hidden: lstm_hidden,
        }
    }

    pub fn zero_state(&self, batch: i64) -> State {
        let actor = self.lstm.zero_state(batch);
        match &self.critic_lstm {
            None => actor,
            Some(critic) => {
                let critic = critic.zero_state(batch);
                nn::LSTMState((
                    Tensor::cat(&[&actor.0 .0, &critic.0 .0], 0),
                    Tensor::cat(&[&actor.0 .1, &critic.0 .1], 0),
                ))
            }
        }
    }

    /// A whole batch of sequences in one LSTM call. `x: [N, T, obs]`; returns logits `[N, T, 6]`,
    /// values `[N, T]` and the state after the last step.
    pub fn forward_seq(&self, x: &Tensor, state: &State) -> (Tensor, Tensor, State) {
        let (n, t) = (x.size()[0], x.size()[1]);
        let (logits, value, state) = self.forward_flat(x, state);
        (logits.view([n, t, -1]), value.view([n, t]), state)
    }

    /// As [`Net::forward_seq`] with the steps flattened: logits `[N * T, 6]`, values `[N * T]`.
    /// The heads run on a 2-D input so each linear layer is one `addmm` in the autograd graph.
    pub fn forward_flat(&self, x: &Tensor, state: &State) -> (Tensor, Tensor, State) {
        let Some(critic_lstm) = &self.critic_lstm else {
            let (out, state) = self.lstm.seq_init(x, state);
            let (logits, value) = self.heads_of(&out.reshape([-1, self.hidden]), None);
            return (logits, value, state);
        };
        // The actor's layers, then the critic's.
        let half = self.layers / 2;
        let part = |s: &Tensor, k: i64| s.narrow(0, k * half, half);
        let (h, c) = (&state.0 .0, &state.0 .1);
        let (out, actor_state) = self
            .lstm
            .seq_init(x, &nn::LSTMState((part(h, 0), part(c, 0))));
        let (critic_out, critic_state) =
            critic_lstm.seq_init(x, &nn::LSTMState((part(h, 1), part(c, 1))));
        let (logits, value) = self.heads_of(
            &out.reshape([-1, self.hidden]),
            Some(&critic_out.reshape([-1, self.hidden])),
        );
        let state = nn::LSTMState((
            Tensor::cat(&[&actor_state.0 .0, &critic_state.0 .0], 0),
            Tensor::cat(&[&actor_state.0 .1, &critic_state.0 .1], 0),
        ));
        (logits, value, state)
    }

    /// The logits and values from the LSTM's output `out` (`[N * T, hidden]`), the critic
    /// reading `critic_out` instead when it has an LSTM of its own.
    fn heads_of(&self, out: &Tensor, critic_out: Option<&Tensor>) -> (Tensor, Tensor) {
        match &self.heads {
            HeadNets::Shared(net) => {
                let y = net.forward(out);
                let n_act = auv_schemas::NUM_ACTIONS as i64;
                (y.narrow(1, 0, n_act), y.select(1, n_act))
            }
            HeadNets::Separate {
                actor,
                critic,
                detached,
            } => {
                let value = match critic_out {
                    Some(own) => critic.forward(own),
                    None if *detached => critic.forward(&out.detach()),
                    None => critic.forward(out),
                };
                (actor.forward(out), value.squeeze_dim(1))
            }
        }
    }
}

/// Zeroes the state of the rows where `starts` (`[N]`, 1.0 = a new episode begins) is set.
pub fn reset_state(state: &State, starts: &Tensor) -> State {
    let keep = (starts.ones_like() - starts).view([1, -1, 1]);
    nn::LSTMState((&state.0 .0 * &keep, &state.0 .1 * &keep))
}

/// Masked log-probabilities: masked actions get probability 0 and no gradient. `mask` is a bool
/// tensor broadcastable to `logits`, true = allowed.
pub fn masked_log_softmax(logits: &Tensor, mask: &Tensor) -> Tensor {
    logits
        .masked_fill(&mask.logical_not(), MASKED_LOGIT)
        .log_softmax(-1, Kind::Float)
}

/// Entropy of the categorical distribution from masked log-probabilities.
pub fn entropy(logp: &Tensor) -> Tensor {
    -(logp.exp() * logp).sum_dim_intlist(-1, false, Kind::Float)
}

/// Bool mask `[.., 6]` from the env's bit masks (bit i = action i allowed).
pub fn mask_tensor(bits: &[u8]) -> Tensor {
    let v: Vec<bool> = bits
        .iter()
        .flat_map(|m| (0..6).map(move |a| m & (1 << a) != 0))
        .collect();
    Tensor::from_slice(&v).view([bits.len() as i64, 6])
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn masked_action_has_zero_probability_and_zero_gradient() {
        let logits = Tensor::from_slice(&[1.0f32, 2.0, 3.0, 0.5, -1.0, 0.0])
            .view([1, 6])
            .set_requires_grad(true);
        let mask = mask_tensor(&[0b110111]); // action 3 masked
        let logp = masked_log_softmax(&logits, &mask);
        let p: Vec<f32> = Vec::try_from(logp.exp().view([-1])).unwrap();
        assert_eq!(p[3], 0.0);
        // The five remaining actions share the softmax of their own logits.
        let z: f32 = [1.0f32, 2.0, 3.0, -1.0, 0.0].iter().map(|x| x.exp()).sum();
        assert!((p[2] - 3f32.exp() / z).abs() < 1e-6);
        let ent = entropy(&logp);
        assert!(f64::try_from(&ent).unwrap().is_finite());
        // Loss touching every log-prob, including the masked one.
        let loss = logp.sum(Kind::Float) + ent.sum(Kind::Float);
        loss.backward();
        let g: Vec<f32> = Vec::try_from(logits.grad().view([-1])).unwrap();
        assert_eq!(g[3], 0.0, "gradient flowed into a masked logit: {g:?}");
        assert!(g[0] != 0.0);
    }

    #[test]
    fn state_reset_zeroes_only_started_rows() {
        let vs = nn::VarStore::new(Device::Cpu);
        let net = Net::new(&vs.root(), 3, 4, 1, 8, Heads::Separate);
        let s = nn::LSTMState((
            Tensor::ones([1, 3, 4], (Kind::Float, Device::Cpu)),
            Tensor::full([1, 3, 4], 2.0, (Kind::Float, Device::Cpu)),
        ));
        let r = reset_state(&s, &Tensor::from_slice(&[0.0f32, 1.0, 0.0]));
        let h: Vec<f32> =
            Vec::try_from(r.0 .0.sum_dim_intlist(-1, false, Kind::Float).view([-1])).unwrap();
        let c: Vec<f32> =
            Vec::try_from(r.0 .1.sum_dim_intlist(-1, false, Kind::Float).view([-1])).unwrap();
        assert_eq!(h, vec![4.0, 0.0, 4.0]);
        assert_eq!(c, vec![8.0, 0.0, 8.0]);
        // After a reset, the output equals that of a fresh zero state.
        let x = Tensor::randn([3, 5, 3], (Kind::Float, Device::Cpu));
        let (l1, _, _) = net.forward_seq(&x, &r);
        let (l0, _, _) = net.forward_seq(&x.narrow(0, 1, 1), &net.zero_state(1));
        let diff = f64::try_from((l1.narrow(0, 1, 1) - &l0).abs().max()).unwrap();
        assert!(diff < 1e-6);
        let (l2, _, _) = net.forward_seq(&x.narrow(0, 0, 1), &net.zero_state(1));
        assert!(
            f64::try_from((l1.narrow(0, 0, 1) - l2).abs().max()).unwrap() > 1e-6,
            "row 0 kept its state"
        );
    }
    /// The L1 norm of `name`'s gradient; an undefined gradient is one that nothing sent.
    fn abs_grad_sum(vs: &nn::VarStore, name: &str) -> f64 {
        let g = vs.variables()[name].grad();
        if g.defined() {
            f64::try_from(g.abs().sum(Kind::Float)).unwrap()
        } else {
            0.0
        }
    }

    /// `detached` has `separate`'s weights and outputs; only the critic's gradient differs: it
    /// stops at the LSTM.
    #[test]
    fn a_detached_critic_sends_no_gradient_into_the_lstm() {
        let x = Tensor::randn([2, 5, 3], (Kind::Float, Device::Cpu));
        let first = nn::VarStore::new(Device::Cpu);
        let _ = Net::new(&first.root(), 3, 4, 1, 8, Heads::Separate);
        // (LSTM gradient, critic gradient, logits, values) of the value's loss.
        let run = |heads: Heads| {
            let mut vs = nn::VarStore::new(Device::Cpu);
            let net = Net::new(&vs.root(), 3, 4, 1, 8, heads);
            vs.copy(&first).unwrap();
            let (logits, value, _) = net.forward_flat(&x, &net.zero_state(2));
            value.square().sum(Kind::Float).backward();
            (
                abs_grad_sum(&vs, "lstm.weight_ih_l0"),
                abs_grad_sum(&vs, "critic.l0.weight"),
                Vec::<f32>::try_from(logits.detach().view([-1])).unwrap(),
                Vec::<f32>::try_from(value.detach()).unwrap(),
            )
        };
        let (g_sep, gc_sep, logits_sep, v_sep) = run(Heads::Separate);
        let (g_det, gc_det, logits_det, v_det) = run(Heads::Detached);
        assert!(g_sep > 0.0, "separate: the value trains the LSTM");
        assert_eq!(g_det, 0.0, "detached: the value must not reach the LSTM");
        assert!(
            gc_sep > 0.0 && gc_det > 0.0,
            "both train the critic's own layers"
        );
        assert_eq!(logits_sep, logits_det);
        assert_eq!(v_sep, v_det);
    }

    /// With `critic-lstm` heads each loss trains only its own LSTM, and the state carries both
    /// LSTMs: the critic's layers follow the actor's.
    #[test]
    fn a_critic_lstm_keeps_each_loss_on_its_own_lstm() {
        let x = Tensor::randn([2, 5, 3], (Kind::Float, Device::Cpu));
        let grads = |loss_of: &dyn Fn(&Tensor, &Tensor) -> Tensor| {
            tch::manual_seed(3);
            let vs = nn::VarStore::new(Device::Cpu);
            let net = Net::new(&vs.root(), 3, 4, 1, 8, Heads::CriticLstm);
            let state = net.zero_state(2);
            assert_eq!(state.0 .0.size(), [2, 2, 4], "actor's and critic's layer");
            assert_eq!(net.layers, 2);
            let (logits, value, next) = net.forward_flat(&x, &state);
            assert_eq!(next.0 .1.size(), [2, 2, 4]);
            loss_of(&logits, &value).backward();
            (
                abs_grad_sum(&vs, "lstm.weight_ih_l0"),
                abs_grad_sum(&vs, "critic_lstm.weight_ih_l0"),
            )
        };
        let (actor, critic) = grads(&|_, v| v.square().sum(Kind::Float));
        assert_eq!(actor, 0.0, "the value reached the actor's LSTM");
        assert!(critic > 0.0, "the value must train the critic's LSTM");
        let (actor, critic) = grads(&|l, _| l.square().sum(Kind::Float));
        assert!(actor > 0.0, "the logits must train the actor's LSTM");
        assert_eq!(critic, 0.0, "the logits reached the critic's LSTM");
    }

    /// Feeding a sequence in two halves, through the state, gives the outputs of one call: the
    /// combined state carries both LSTMs from one call to the next.
    #[test]
    fn a_critic_lstm_state_carries_both_lstms_across_calls() {
        let vs = nn::VarStore::new(Device::Cpu);
        let net = Net::new(&vs.root(), 3, 4, 1, 8, Heads::CriticLstm);
        let x = Tensor::randn([2, 6, 3], (Kind::Float, Device::Cpu));
        let (l_all, v_all, _) = net.forward_seq(&x, &net.zero_state(2));
        let (l1, v1, mid) = net.forward_seq(&x.narrow(1, 0, 3), &net.zero_state(2));
        let (l2, v2, _) = net.forward_seq(&x.narrow(1, 3, 3), &mid);
        let max_diff = |a: &Tensor, b: &Tensor| f64::try_from((a - b).abs().max()).unwrap();
        assert!(max_diff(&l_all, &Tensor::cat(&[l1, l2], 1)) < 1e-6);
        assert!(max_diff(&v_all, &Tensor::cat(&[v1, v2], 1)) < 1e-6);
        // Zeroing the critic's half of the state changes the values, not the logits.
        let (h, c) = (&mid.0 .0, &mid.0 .1);
        let half =
            |s: &Tensor| Tensor::cat(&[s.narrow(0, 0, 1), s.narrow(0, 1, 1).zeros_like()], 0);
        let (l3, v3, _) = net.forward_seq(&x.narrow(1, 3, 3), &nn::LSTMState((half(h), half(c))));
        let (l2, v2, _) = net.forward_seq(&x.narrow(1, 3, 3), &mid);
        assert_eq!(max_diff(&l2, &l3), 0.0);
        assert!(max_diff(&v2, &v3) > 1e-6);
    }
}
