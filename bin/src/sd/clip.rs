//! The CLIP text encoder (transformers' `CLIPTextModel`), forward only: SD conditions on
//! its last hidden state for the empty prompt, computed once per run.
//!
//! Module tree (weight names): `text_model.embeddings.{token,position}_embedding`,
//! `text_model.encoder.layers.<i>.{layer_norm1, self_attn.{q,k,v,out}_proj, layer_norm2,
//! mlp.{fc1,fc2}}`, `text_model.final_layer_norm`. Pre-LayerNorm blocks, causal
//! self-attention, quick-GELU MLP.
use super::config::ClipConfig;
use super::heads::{merge_heads, split_heads};
use super::Result;
use crate::weights::VarBuilder;
use dstyle_engine::{DType, Graph, Tensor};
use dstyle_kernels::attention::Attention;
use dstyle_kernels::core;
use dstyle_kernels::embed::embedding;
use dstyle_kernels::nn::act::{activation, Activation};
use dstyle_kernels::nn::linear::Linear;
use dstyle_kernels::nn::norm::LayerNorm;

/// The token ids of the empty prompt: start, then end ×76 (the end token pads).
pub fn empty_prompt_tokens() -> Vec<u32> {
    let mut t = vec![49407u32; 77];
    t[0] = 49406;
    t
}

struct LinearW {
    lin: Linear,
    w: Tensor,
    b: Tensor,
}

impl LinearW {
    fn load(vb: &VarBuilder<'_>, inp: usize, out: usize) -> Result<LinearW> {
        Ok(LinearW { lin: Linear::new(inp, out), w: vb.get("weight", &[out, inp])?, b: vb.get("bias", &[out])? })
    }
    fn forward(&self, g: &mut Graph, name: &str, x: &Tensor, y: &Tensor) -> Result<()> {
        Ok(self.lin.forward(g, name, x, &self.w, Some(&self.b), y, false)?)
    }
}

struct LayerNormW {
    ln: LayerNorm,
    w: Tensor,
    b: Tensor,
}

impl LayerNormW {
    fn load(vb: &VarBuilder<'_>, c: usize, eps: f32) -> Result<LayerNormW> {
        Ok(LayerNormW { ln: LayerNorm { channels: c, eps }, w: vb.get("weight", &[c])?, b: vb.get("bias", &[c])? })
    }
    fn forward(&self, g: &mut Graph, name: &str, x: &Tensor, y: &Tensor) -> Result<()> {
        let rows = x.len() / self.ln.channels;
        let stats = Tensor::transient(g.device(), &format!("{name}.stats"), &[rows, 2], DType::F32);
        Ok(self.ln.forward(g, name, x, &self.w, &self.b, y, &stats)?)
    }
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
                    ln1: LayerNormW::load(&l.pp("layer_norm1"), h, eps)?,
                    q: LinearW::load(&at.pp("q_proj"), h, h)?,
                    k: LinearW::load(&at.pp("k_proj"), h, h)?,
                    v: LinearW::load(&at.pp("v_proj"), h, h)?,
                    out: LinearW::load(&at.pp("out_proj"), h, h)?,
                    ln2: LayerNormW::load(&l.pp("layer_norm2"), h, eps)?,
                    fc1: LinearW::load(&l.pp("mlp").pp("fc1"), h, m)?,
                    fc2: LinearW::load(&l.pp("mlp").pp("fc2"), m, h)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(ClipTextEncoder {
            token_embedding: emb.pp("token_embedding").get("weight", &[c.vocab_size, h])?,
            position_embedding: emb.pp("position_embedding").get("weight", &[c.max_position_embeddings, h])?,
            layers,
            final_ln: LayerNormW::load(&tm.pp("final_layer_norm"), h, eps)?,
            dtype: vb.dtype(),
            config,
        })
    }

    /// Adds the forward for `ids` (`[T]` u32) and returns the last hidden state
    /// `[T, hidden]` (written into `out` when given, else a transient).
    pub fn forward(&self, g: &mut Graph, name: &str, ids: &Tensor, out: Option<&Tensor>) -> Result<Tensor> {
        let c = &self.config;
        let (t, h) = (ids.len(), c.hidden_size);
        let heads = c.num_attention_heads;
        let d = h / heads;
        let dev = g.device().clone();
        let tr = |n: &str, shape: &[usize]| Tensor::transient(&dev, n, shape, self.dtype);
        let mut x = tr(&format!("{name}.embeddings"), &[t, h]);
        embedding(g, &format!("{name}.embeddings"), ids, &self.token_embedding, &self.position_embedding, &x)?;
        let act = if c.hidden_act == "gelu" { Activation::Gelu } else { Activation::QuickGelu };
        for (i, l) in self.layers.iter().enumerate() {
            let p = format!("{name}.encoder.layers.{i}");
            let hn = tr(&format!("{p}.layer_norm1"), &[t, h]);
            l.ln1.forward(g, &format!("{p}.layer_norm1"), &x, &hn)?;
            let mut qkv = vec![];
            for (nm, lin) in [("q_proj", &l.q), ("k_proj", &l.k), ("v_proj", &l.v)] {
                let flat = tr(&format!("{p}.self_attn.{nm}"), &[t, h]);
                lin.forward(g, &format!("{p}.self_attn.{nm}"), &hn, &flat)?;
                let split = tr(&format!("{p}.self_attn.{nm}.heads"), &[1, heads, t, d]);
                split_heads(g, &format!("{p}.self_attn.{nm}.heads"), &flat, &split, 1, t, heads, d)?;
                qkv.push(split);
            }
            let att = Attention::new(1, heads, t, t, d).causal(true);
            let o = tr(&format!("{p}.self_attn.attention"), &[1, heads, t, d]);
            let lse = Tensor::transient(&dev, &format!("{p}.self_attn.lse"), &att.row_shape(), DType::F32);
            att.forward(g, &format!("{p}.self_attn.attention"), &qkv[0], &qkv[1], &qkv[2], None, &o, &lse)?;
            let merged = tr(&format!("{p}.self_attn.merge"), &[t, h]);
            merge_heads(g, &format!("{p}.self_attn.merge"), &o, &merged, 1, t, heads, d)?;
            let proj = tr(&format!("{p}.self_attn.out_proj"), &[t, h]);
            l.out.forward(g, &format!("{p}.self_attn.out_proj"), &merged, &proj)?;
            let x1 = tr(&format!("{p}.residual1"), &[t, h]);
            core::add(g, &format!("{p}.residual1"), &x, &proj, &x1)?;
            let hn2 = tr(&format!("{p}.layer_norm2"), &[t, h]);
            l.ln2.forward(g, &format!("{p}.layer_norm2"), &x1, &hn2)?;
            let f1 = tr(&format!("{p}.mlp.fc1"), &[t, c.intermediate_size]);
            l.fc1.forward(g, &format!("{p}.mlp.fc1"), &hn2, &f1)?;
            let a1 = tr(&format!("{p}.mlp.act"), &[t, c.intermediate_size]);
            activation(g, &format!("{p}.mlp.act"), act, &f1, &a1)?;
            let f2 = tr(&format!("{p}.mlp.fc2"), &[t, h]);
            l.fc2.forward(g, &format!("{p}.mlp.fc2"), &a1, &f2)?;
            let x2 = tr(&format!("{p}.residual2"), &[t, h]);
            core::add(g, &format!("{p}.residual2"), &x1, &f2, &x2)?;
            x = x2;
        }
        let y = match out {
            Some(o) => o.clone(),
            None => tr(&format!("{name}.final_layer_norm"), &[t, h]),
        };
        self.final_ln.forward(g, &format!("{name}.final_layer_norm"), &x, &y)?;
        Ok(y)
    }
}
