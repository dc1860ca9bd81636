//! The CLIP text encoder (transformers' `CLIPTextModel`), forward only: SD conditions on
//! its last hidden state for the empty prompt, computed once per run.
//!
//! Module tree (weight names): `text_model.embeddings.{token,position}_embedding`,
//! `text_model.encoder.layers.<i>.{layer_norm1, self_attn.{q,k,v,out}_proj, layer_norm2,
//! mlp.{fc1,fc2}}`, `text_model.final_layer_norm`. Pre-LayerNorm blocks, causal
//! self-attention, quick-GELU MLP.
use super::config::ClipConfig;
use super::load::LoadLayers;
use super::Result;
use crate::weights::VarBuilder;
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::autodiff::{LayerNormW, LinearW, Net, Tape};
use dstyle_kernels::core;
use dstyle_kernels::nn::act::Activation;
use dstyle_kernels::nn::attention::{Attention, AttentionIo, Keys};
use dstyle_kernels::nn::embed::embedding;

/// The token ids of the empty prompt: start, then end ×76 (the end token pads).
pub fn empty_prompt_tokens() -> Vec<u32> {
    let mut t = vec![49407u32; 77];
    t[0] = 49406;
    t
}

struct Layer {
    ln1: LayerNormW,
    q: LinearW,
    k: LinearW,
    v: LinearW,
    out: LinearW,
    ln2: LayerNormW,
    fc1: LinearW,
    fc2: LinearW,
}

/// A loaded CLIP text encoder.
pub struct ClipTextEncoder {
    /// Its configuration.
    pub config: ClipConfig,
    token_embedding: Tensor,
    position_embedding: Tensor,
    layers: Vec<Layer>,
    final_ln: LayerNormW,
    dtype: DType,
}

impl std::fmt::Debug for ClipTextEncoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "ClipTextEncoder({:?})", self.config)
    }
}

impl ClipTextEncoder {
    /// Loads the weights below `vb` (the file root: names start with `text_model.`).
    pub fn load(vb: &VarBuilder<'_>, config: ClipConfig) -> Result<ClipTextEncoder> {
        let c = &config;
        let tm = vb.pp("text_model");
        let emb = tm.pp("embeddings");
        let (h, m, eps) = (c.hidden_size, c.intermediate_size, c.layer_norm_eps);
        let layers = (0..c.num_hidden_layers)
            .map(|i| {
                let l = tm.pp("encoder").pp("layers").pp(i);
                let at = l.pp("self_attn");
                Ok(Layer {
                    ln1: l.pp("layer_norm1").load_layer_norm(h, eps)?,
                    q: at.pp("q_proj").load_linear(h, h, true)?,
                    k: at.pp("k_proj").load_linear(h, h, true)?,
                    v: at.pp("v_proj").load_linear(h, h, true)?,
                    out: at.pp("out_proj").load_linear(h, h, true)?,
                    ln2: l.pp("layer_norm2").load_layer_norm(h, eps)?,
                    fc1: l.pp("mlp").pp("fc1").load_linear(h, m, true)?,
                    fc2: l.pp("mlp").pp("fc2").load_linear(m, h, true)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(ClipTextEncoder {
            token_embedding: emb.pp("token_embedding").get("weight", &[c.vocab_size, h])?,
            position_embedding: emb.pp("position_embedding").get("weight", &[c.max_position_embeddings, h])?,
            layers,
            final_ln: tm.pp("final_layer_norm").load_layer_norm(h, eps)?,
            dtype: vb.dtype(),
            config,
        })
    }

    /// Adds the forward for `ids` (`[T]` u32) and returns the last hidden state
    /// `[T, hidden]` (copied into `out` when given). Forward only: the text encoder is
    /// run once per run and nothing is differentiated through it.
    pub fn forward(&self, g: &mut Graph, name: &str, ids: &Tensor, out: Option<&Tensor>) -> Result<Tensor> {
        let c = &self.config;
        let (t, h) = (ids.len(), c.hidden_size);
        let heads = c.num_attention_heads;
        let d = h / heads;
        let dev = g.device().clone();
        let x0 = Tensor::transient(&dev, &format!("{name}.embeddings"), &[t, h], self.dtype);
        embedding(g, &format!("{name}.embeddings"), ids, &self.token_embedding, &self.position_embedding, &x0)?;
        let act = if c.hidden_act == "gelu" { Activation::Gelu } else { Activation::QuickGelu };
        let mut tape = Tape::new();
        let mut net = Net::new(g, &mut tape, self.dtype, false);
        // Token-major [1, T, H·D] so the head split/merge nodes apply.
        let mut x = x0.reshape(&[1, t, h])?;
        for (i, l) in self.layers.iter().enumerate() {
            let p = format!("{name}.encoder.layers.{i}");
            let hn = net.layer_norm(&format!("{p}.layer_norm1"), &l.ln1, &x)?;
            let mut qkv = vec![];
            for (nm, lin) in [("q_proj", &l.q), ("k_proj", &l.k), ("v_proj", &l.v)] {
                let flat = net.linear(&format!("{p}.self_attn.{nm}"), lin, &hn)?;
                qkv.push(net.split_heads(&format!("{p}.self_attn.{nm}.heads"), &flat, heads)?);
            }
            // Causal attention (Net::attention is the UNet's non-causal one).
            let att = Attention::new(1, heads, t, t, d).causal(true);
            let o = net.tensor(&format!("{p}.self_attn.attention"), &[1, heads, t, d]);
            let lse = net.tensor_f32(&format!("{p}.self_attn.lse"), &att.row_shape());
            let io = AttentionIo { q: &qkv[0], k: &qkv[1], v: &qkv[2], keys: Keys::Plain { bias: None }, o: &o, lse: &lse };
            att.forward(net.g, &format!("{p}.self_attn.attention"), &io)?;
            let merged = net.merge_heads(&format!("{p}.self_attn.merge"), &o)?;
            let proj = net.linear(&format!("{p}.self_attn.out_proj"), &l.out, &merged)?;
            let x1 = net.add(&format!("{p}.residual1"), &x, &proj)?;
            let hn2 = net.layer_norm(&format!("{p}.layer_norm2"), &l.ln2, &x1)?;
            let f1 = net.linear(&format!("{p}.mlp.fc1"), &l.fc1, &hn2)?;
            let a1 = net.act(&format!("{p}.mlp.act"), act, &f1)?;
            let f2 = net.linear(&format!("{p}.mlp.fc2"), &l.fc2, &a1)?;
            x = net.add(&format!("{p}.residual2"), &x1, &f2)?;
        }
        let y = net.layer_norm(&format!("{name}.final_layer_norm"), &self.final_ln, &x)?.reshape(&[t, h])?;
        match out {
            Some(o) => {
                core::copy(g, &format!("{name}.out"), &y, o)?;
                Ok(o.clone())
            }
            None => Ok(y),
        }
    }
}
