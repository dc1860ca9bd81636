//! Finding the Stable Diffusion 1.5 weights for the CLI: an explicit `--model` path, else
//! the Hugging Face hub cache, else an error saying exactly what to download. The
//! `--model` value [`RANDOM_MODEL`] asks for the bundled small random-weight model of
//! the SD1.5 layout explicitly, without looking for weights anywhere.
use super::{Result, SdError};
use std::ffi::OsString;
use std::path::{Path, PathBuf};

/// Hub repositories holding SD1.5 in the diffusers layout, in order of preference.
pub const SD15_REPOS: [&str; 2] = ["models--stable-diffusion-v1-5--stable-diffusion-v1-5", "models--runwayml--stable-diffusion-v1-5"];

/// Single-file checkpoints at the root of those repositories, used when a snapshot
/// lacks the diffusers folders.
const SINGLE_FILES: [&str; 2] = ["v1-5-pruned-emaonly.safetensors", "v1-5-pruned.safetensors"];

/// The command that fetches the parts we use.
pub const DOWNLOAD_HINT: &str =
    "huggingface-cli download stable-diffusion-v1-5/stable-diffusion-v1-5 --include \"unet/*\" \"vae/*\" \"text_encoder/*\"";

/// The `--model` value of `dstyle-vk run` that selects the bundled small randomly
/// initialised model of the SD1.5 layout (`crate::stylize::demo::demo_model`) without
/// searching for weights: neither the Hugging Face cache nor anything else is looked at,
/// so the run is the same on every machine (what the tests use). A folder that happens
/// to be called `random` is passed as `./random`.
pub const RANDOM_MODEL: &str = "random";

/// Whether a `--model` value is [`RANDOM_MODEL`] (the exact word, not a path to it).
pub fn is_random_model(model: &Path) -> bool {
    model.as_os_str() == RANDOM_MODEL
}

/// The model `dstyle-vk run` uses: `Ok(None)` for the bundled random-weight model, which
/// is chosen by `--model random` ([`RANDOM_MODEL`]) or, for `--demo` without `--model`,
/// when no SD1.5 weights are found; otherwise the weights [`locate_sd15`] finds (an
/// explicit `--model` that cannot be used is an error, with or without `--demo`).
pub fn locate_run_model(explicit: Option<&Path>, demo: bool) -> Result<Option<PathBuf>> {
    if explicit.is_some_and(is_random_model) {
        return Ok(None);
    }
    match locate_sd15(explicit) {
        Ok(p) => Ok(Some(p)),
        Err(_) if demo && explicit.is_none() => Ok(None),
        Err(e) => Err(e),
    }
}

/// The model to use: `explicit` (a diffusers folder or a single-file checkpoint, or a
/// hub repository folder `models--…`) when given, else the first SD1.5 snapshot in the
/// Hugging Face cache (`$HF_HUB_CACHE`, `$HF_HOME/hub`, `~/.cache/huggingface/hub`;
/// the `refs/main` snapshot first). The error says what to download and where.
pub fn locate_sd15(explicit: Option<&Path>) -> Result<PathBuf> {
    let var = |k: &str| std::env::var_os(k).filter(|v| !v.is_empty());
    locate_sd15_in(explicit, &hub_cache_dirs(var("HF_HUB_CACHE"), var("HF_HOME"), var("HOME")))
}

/// The hub cache folders to search, in order, from `$HF_HUB_CACHE`, `$HF_HOME` and `$HOME`.
pub fn hub_cache_dirs(hf_hub_cache: Option<OsString>, hf_home: Option<OsString>, home: Option<OsString>) -> Vec<PathBuf> {
    let mut v = vec![];
    if let Some(c) = hf_hub_cache {
        v.push(PathBuf::from(c));
    }
    if let Some(h) = hf_home {
        v.push(PathBuf::from(h).join("hub"));
    }
    if let Some(h) = home {
        v.push(PathBuf::from(h).join(".cache").join("huggingface").join("hub"));
    }
    v.dedup();
    v
}

/// A diffusers folder with the three parts we use, each with `config.json` and weights.
pub fn is_diffusers_folder(dir: &Path) -> bool {
    ["unet", "vae", "text_encoder"].iter().all(|c| {
        let d = dir.join(c);
        d.join("config.json").is_file()
            && std::fs::read_dir(&d)
                .map(|rd| rd.flatten().any(|e| e.path().extension().is_some_and(|x| x == "safetensors") && e.path().is_file()))
                .unwrap_or(false)
    })
}

/// The usable model in one hub repository folder (`models--…`): the `refs/main`
/// snapshot first, then the others by name; a diffusers layout, else a single file.
fn in_repo(repo: &Path) -> Option<PathBuf> {
    let snaps = repo.join("snapshots");
    let mut order = vec![];
    if let Ok(rev) = std::fs::read_to_string(repo.join("refs").join("main")) {
        order.push(snaps.join(rev.trim()));
    }
    if let Ok(rd) = std::fs::read_dir(&snaps) {
        let mut others: Vec<PathBuf> = rd.flatten().map(|e| e.path()).filter(|p| p.is_dir()).collect();
        others.sort();
        order.extend(others);
    }
    order
        .iter()
        .find(|s| is_diffusers_folder(s))
        .cloned()
        .or_else(|| order.iter().flat_map(|s| SINGLE_FILES.iter().map(move |f| s.join(f))).find(|f| f.is_file()))
}

/// [`locate_sd15`] over the given cache folders.
pub fn locate_sd15_in(explicit: Option<&Path>, caches: &[PathBuf]) -> Result<PathBuf> {
    if let Some(p) = explicit {
        if is_random_model(p) {
            return Err(SdError::Config {
                file: p.to_path_buf(),
                reason: format!(
                    "--model {RANDOM_MODEL} (the bundled random-weight model) is only available to `dstyle-vk run`; \
                     a folder of that name is ./{RANDOM_MODEL}"
                ),
            });
        }
        if p.is_file() {
            return Ok(p.to_path_buf());
        }
        if p.is_dir() {
            if is_diffusers_folder(p) {
                return Ok(p.to_path_buf());
            }
            if p.join("snapshots").is_dir() {
                if let Some(found) = in_repo(p) {
                    return Ok(found);
                }
            }
            return Err(SdError::Config {
                file: p.to_path_buf(),
                reason: "not a Stable Diffusion model: a diffusers folder has unet/, vae/ and text_encoder/, each with config.json \
                         and *.safetensors (or pass a single-file *.safetensors checkpoint)"
                    .into(),
            });
        }
        return Err(SdError::Config { file: p.to_path_buf(), reason: "--model: no such file or folder".into() });
    }
    for cache in caches {
        for repo in SD15_REPOS {
            if let Some(found) = in_repo(&cache.join(repo)) {
                return Ok(found);
            }
        }
    }
    let searched = if caches.is_empty() {
        "no Hugging Face cache folder is known (HF_HUB_CACHE, HF_HOME and HOME are unset)".to_string()
    } else {
        format!(
            "searched {} for {}",
            caches.iter().map(|c| c.display().to_string()).collect::<Vec<_>>().join(", "),
            SD15_REPOS.join(" and ")
        )
    };
    let target = caches.first().map(|c| c.display().to_string()).unwrap_or_else(|| "~/.cache/huggingface/hub".into());
    Err(SdError::Config {
        file: "Stable Diffusion 1.5 weights".into(),
        reason: format!(
            "not found ({searched}). Download them into the Hugging Face cache ({target}) with\n    {DOWNLOAD_HINT}\n\
             or pass --model PATH (a diffusers folder with unet/, vae/, text_encoder/, or a single-file *.safetensors checkpoint)"
        ),
    })
}
