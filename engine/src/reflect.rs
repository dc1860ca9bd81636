//! A small SPIR-V reflector: descriptor bindings by name (with their read-only-ness),
//! the push-constant block size, specialization constants by name, and the workgroup
//! size. Enough to bind by name and to check each kernel's push-constant struct.
use crate::error::{EngineError, Result};
use std::collections::HashMap;

/// A descriptor binding of a shader.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BindingInfo {
    /// Instance name of the block (`buffer X { .. } name;`), or the block name when
    /// the instance is anonymous.
    pub name: String,
    /// Binding number (set 0).
    pub binding: u32,
    /// The shader declared it `readonly`.
    pub readonly: bool,
    /// It is a uniform buffer rather than a storage buffer.
    pub uniform: bool,
}

/// A specialization constant.
#[derive(Debug, Clone, PartialEq)]
pub struct SpecInfo {
    /// Name in the shader.
    pub name: String,
    /// Constant id.
    pub id: u32,
    /// Default value bits.
    pub default: u32,
    /// Whether it is a bool (`VkBool32`).
    pub is_bool: bool,
}

/// What a shader exposes.
#[derive(Debug, Clone, Default)]
pub struct Reflection {
    /// Descriptor bindings (set 0), sorted by binding number.
    pub bindings: Vec<BindingInfo>,
    /// Push-constant block size in bytes (0 if none).
    pub push_constant_size: u32,
    /// Specialization constants.
    pub spec_constants: Vec<SpecInfo>,
    /// Workgroup size: per dimension either a literal or a spec-constant id.
    pub local_size: [LocalDim; 3],
}

/// One workgroup-size dimension.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LocalDim {
    /// A literal size.
    #[default]
    Unknown,
    /// Fixed in the shader.
    Literal(u32),
    /// From a specialization constant (id, default).
    Spec(u32, u32),
}

impl Reflection {
    /// Workgroup size for the given spec-constant values (id → bits).
    pub fn workgroup_size(&self, spec: &HashMap<u32, u32>) -> [u32; 3] {
        self.local_size.map(|d| match d {
            LocalDim::Unknown => 1,
            LocalDim::Literal(v) => v,
            LocalDim::Spec(id, def) => spec.get(&id).copied().unwrap_or(def),
        })
    }
    /// Finds a binding by name.
    pub fn binding(&self, name: &str) -> Option<&BindingInfo> {
        self.bindings.iter().find(|b| b.name == name)
    }
}

fn string_at(words: &[u32]) -> String {
    let mut bytes = vec![];
    'outer: for w in words {
        for b in w.to_le_bytes() {
            if b == 0 {
                break 'outer;
            }
            bytes.push(b);
        }
    }
    String::from_utf8_lossy(&bytes).into_owned()
}

#[derive(Clone, Debug)]
enum Ty {
    Scalar(u32),      // bytes
    Vector(u32, u32), // component type id, count
    Matrix(u32, u32), // column type id, count
    Array(u32, u32),  // element type, length constant id
    RuntimeArray,
    Struct(Vec<u32>),
    Pointer(u32), // pointee
}

/// Reflects a SPIR-V module.
pub fn reflect(shader: &str, words: &[u32]) -> Result<Reflection> {
    let err = |reason: String| EngineError::Reflect { shader: shader.to_string(), reason };
    if words.len() < 5 || words[0] != 0x0723_0203 {
        return Err(err("not a SPIR-V module (bad magic)".into()));
    }
    let mut names: HashMap<u32, String> = HashMap::new();
    let mut decorations: HashMap<u32, Vec<(u32, Vec<u32>)>> = HashMap::new();
    let mut member_decorations: HashMap<(u32, u32), Vec<(u32, Vec<u32>)>> = HashMap::new();
    let mut types: HashMap<u32, Ty> = HashMap::new();
    let mut constants: HashMap<u32, u32> = HashMap::new();
    let mut spec_consts: HashMap<u32, (u32, bool)> = HashMap::new(); // id -> (default, is_bool)
    let mut composites: HashMap<u32, Vec<u32>> = HashMap::new();
    let mut variables: Vec<(u32, u32, u32)> = vec![]; // (result id, pointer type, storage class)
    let mut literal_local = None;

    let mut i = 5;
    while i < words.len() {
        let wc = (words[i] >> 16) as usize;
        let op = words[i] & 0xffff;
        if wc == 0 || i + wc > words.len() {
            return Err(err(format!("malformed instruction at word {i}")));
        }
        let a = &words[i + 1..i + wc];
        match op {
            5 if !a.is_empty() => {
                names.insert(a[0], string_at(&a[1..]));
            }
            16 if a.len() >= 5 && a[1] == 17 => literal_local = Some([a[2], a[3], a[4]]),
            71 if a.len() >= 2 => decorations.entry(a[0]).or_default().push((a[1], a[2..].to_vec())),
            72 if a.len() >= 3 => member_decorations.entry((a[0], a[1])).or_default().push((a[2], a[3..].to_vec())),
            20 => {
                types.insert(a[0], Ty::Scalar(4));
            }
            21 | 22 if a.len() >= 2 => {
                types.insert(a[0], Ty::Scalar(a[1] / 8));
            }
            23 if a.len() >= 3 => {
                types.insert(a[0], Ty::Vector(a[1], a[2]));
            }
            24 if a.len() >= 3 => {
                types.insert(a[0], Ty::Matrix(a[1], a[2]));
            }
            28 if a.len() >= 3 => {
                types.insert(a[0], Ty::Array(a[1], a[2]));
            }
            29 => {
                types.insert(a[0], Ty::RuntimeArray);
            }
            30 => {
                types.insert(a[0], Ty::Struct(a[1..].to_vec()));
            }
            32 if a.len() >= 3 => {
                types.insert(a[0], Ty::Pointer(a[2]));
            }
            43 if a.len() >= 3 => {
                constants.insert(a[1], a[2]);
            }
            48 | 49 if a.len() >= 2 => {
                spec_consts.insert(a[1], (u32::from(op == 48), true));
            }
            50 if a.len() >= 3 => {
                spec_consts.insert(a[1], (a[2], false));
                constants.insert(a[1], a[2]);
            }
            51 if a.len() >= 2 => {
                composites.insert(a[1], a[2..].to_vec());
            }
            59 if a.len() >= 3 => variables.push((a[1], a[0], a[2])),
            _ => {}
        }
        i += wc;
    }

    let deco = |id: u32, d: u32| decorations.get(&id).and_then(|v| v.iter().find(|(k, _)| *k == d)).map(|(_, args)| args.clone());
    let size_of = |id: u32| -> Result<u32> {
        fn go(
            id: u32,
            types: &HashMap<u32, Ty>,
            constants: &HashMap<u32, u32>,
            deco: &dyn Fn(u32, u32) -> Option<Vec<u32>>,
            depth: u32,
        ) -> Option<u32> {
            if depth > 16 {
                return None;
            }
            match types.get(&id)? {
                Ty::Scalar(b) => Some(*b),
                Ty::Vector(c, n) => Some(go(*c, types, constants, deco, depth + 1)? * n),
                Ty::Matrix(c, n) => Some(go(*c, types, constants, deco, depth + 1)? * n),
                Ty::Array(e, len) => {
                    let stride = deco(id, 6).and_then(|v| v.first().copied()).or_else(|| go(*e, types, constants, deco, depth + 1))?;
                    Some(stride * constants.get(len)?)
                }
                _ => None,
            }
        }
        go(id, &types, &constants, &deco, 0).ok_or_else(|| err(format!("cannot size type %{id}")))
    };

    let mut refl = Reflection::default();
    for &(var, ptr_ty, storage) in &variables {
        let Some(Ty::Pointer(pointee)) = types.get(&ptr_ty).cloned() else {
            continue;
        };
        match storage {
            2 | 12 => {
                let Some(binding) = deco(var, 33).and_then(|v| v.first().copied()) else {
                    continue;
                };
                let set = deco(var, 34).and_then(|v| v.first().copied()).unwrap_or(0);
                if set != 0 {
                    return Err(err(format!("binding {binding} uses descriptor set {set}; only set 0 is supported")));
                }
                let is_buffer_block = deco(pointee, 3).is_some();
                let uniform = storage == 2 && !is_buffer_block;
                let members = match types.get(&pointee) {
                    Some(Ty::Struct(m)) => m.len() as u32,
                    _ => 0,
                };
                let var_ro = deco(var, 24).is_some();
                let members_ro = members > 0
                    && (0..members).all(|m| member_decorations.get(&(pointee, m)).is_some_and(|v| v.iter().any(|(d, _)| *d == 24)));
                let name = names
                    .get(&var)
                    .filter(|n| !n.is_empty())
                    .or_else(|| names.get(&pointee))
                    .cloned()
                    .unwrap_or_else(|| format!("binding{binding}"));
                refl.bindings.push(BindingInfo { name, binding, readonly: uniform || var_ro || members_ro, uniform });
            }
            9 => {
                if let Some(Ty::Struct(members)) = types.get(&pointee) {
                    let mut end = 0;
                    for (m, &mty) in members.iter().enumerate() {
                        let off = member_decorations
                            .get(&(pointee, m as u32))
                            .and_then(|v| v.iter().find(|(d, _)| *d == 35))
                            .and_then(|(_, a)| a.first().copied())
                            .ok_or_else(|| err(format!("push-constant member {m} has no offset")))?;
                        end = end.max(off + size_of(mty)?);
                    }
                    refl.push_constant_size = end;
                }
            }
            _ => {}
        }
    }
    refl.bindings.sort_by_key(|b| b.binding);
    for w in refl.bindings.windows(2) {
        if w[0].binding == w[1].binding {
            return Err(err(format!("bindings '{}' and '{}' share number {}", w[0].name, w[1].name, w[0].binding)));
        }
    }
    for (&id, &(default, is_bool)) in &spec_consts {
        if let Some(spec_id) = deco(id, 1).and_then(|v| v.first().copied()) {
            refl.spec_constants.push(SpecInfo { name: names.get(&id).cloned().unwrap_or_default(), id: spec_id, default, is_bool });
        }
    }
    refl.spec_constants.sort_by_key(|s| s.id);

    // Workgroup size: a WorkgroupSize built-in (possibly from spec constants) wins.
    let wg_builtin = decorations.iter().find(|(_, v)| v.iter().any(|(d, a)| *d == 11 && a.first() == Some(&25))).map(|(id, _)| *id);
    if let Some(comp) = wg_builtin.and_then(|id| composites.get(&id)) {
        for (k, &c) in comp.iter().take(3).enumerate() {
            refl.local_size[k] = match (spec_consts.get(&c), deco(c, 1)) {
                (Some(&(def, _)), Some(sid)) => LocalDim::Spec(sid[0], def),
                _ => constants.get(&c).map(|&v| LocalDim::Literal(v)).unwrap_or(LocalDim::Unknown),
            };
        }
    } else if let Some(l) = literal_local {
        refl.local_size = l.map(LocalDim::Literal);
    }
    // A spec constant used only as `local_size_*_id` loses its name to the optimiser:
    // name it after the dimension.
    for (k, dim) in refl.local_size.iter().enumerate() {
        if let LocalDim::Spec(id, _) = dim {
            if let Some(sc) = refl.spec_constants.iter_mut().find(|s| s.id == *id && s.name.is_empty()) {
                sc.name = ["local_size_x", "local_size_y", "local_size_z"][k].to_string();
            }
        }
    }
    Ok(refl)
}
