//! Fault injection for tests (a test hook, compiled in, off unless `DSTYLE_FAULT` names a
//! fault). Each fault makes one thing fail the way it fails in the field, so the tests can
//! check what a run does then: the error it prints, the exit code, the checkpoint and the
//! outputs it leaves.
//!
//! `DSTYLE_FAULT` holds one fault or several separated by commas:
//!
//! | fault | effect |
//! |---|---|
//! | `hang@K` | the K-th replay (from 1, counted in this process) of the graph never completes: its submission waits on a semaphore nobody signals, so the host wait's progress watchdog (`DSTYLE_TIMEOUT_S`) fires |
//! | `device-lost@K` | the K-th replay of the graph reports `VK_ERROR_DEVICE_LOST` at submission |
//! | `alloc` | the graph's memory allocation at [`crate::Graph::build`] fails |
//! | `write@K` | the K-th file write through the atomic writer (`dstyle_vk::io::write_atomic`, every output and checkpoint) fails after writing half the file, as on a full disk |
//! | `write-hang@K` | the K-th file write stops forever after writing half its temporary file (so a test can kill the process mid-write) |
//!
//! For the write faults K is a count from 1 (every file write of the process, the run's
//! `run.incomplete` marker first) or a file name: `write@point_cloud.ply` fails the first
//! write of a file of that name, `write-hang@state.safetensors` the first checkpoint.
//!
//! The device faults apply to the graph named `iteration` (the stylisation's) unless a
//! graph is named after a colon: `hang@3:setup.style`, `alloc:render`.
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::OnceLock;

/// The environment variable that names the faults.
pub const FAULT_ENV: &str = "DSTYLE_FAULT";

/// What fails.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FaultKind {
    /// A replay never completes.
    Hang,
    /// A replay reports `VK_ERROR_DEVICE_LOST`.
    DeviceLost,
    /// A graph's allocation fails at build.
    Alloc,
    /// A file write fails.
    Write,
    /// A file write never finishes.
    WriteHang,
}

/// One injected fault.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Fault {
    /// What fails.
    pub kind: FaultKind,
    /// Which occurrence, from 1 (`alloc`: every build of the graph; 0 with `file`).
    pub at: u64,
    /// Write faults: the file name whose first write fails (instead of a count).
    pub file: Option<String>,
    /// The graph it applies to (device faults).
    pub graph: String,
}

/// Parses a `DSTYLE_FAULT` value.
pub fn parse(spec: &str) -> Result<Vec<Fault>, String> {
    let mut out = vec![];
    for item in spec.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let (head, graph) = match item.split_once(':') {
            Some((h, g)) if !g.trim().is_empty() => (h.trim(), g.trim().to_string()),
            Some(_) => return Err(format!("'{item}': an empty graph name after ':'")),
            None => (item, "iteration".to_string()),
        };
        let write_fault = head.starts_with("write@") || head.starts_with("write-hang@");
        let mut file = None;
        let (name, at) = match head.split_once('@') {
            Some((n, k)) if write_fault && k.trim().parse::<u64>().is_err() && !k.trim().is_empty() => {
                file = Some(k.trim().to_string());
                (n.trim(), Some(0))
            }
            Some((n, k)) => {
                let k: u64 = k.trim().parse().map_err(|_| format!("'{item}': '{k}' is not a count (1, 2, …)"))?;
                if k == 0 {
                    return Err(format!("'{item}': counts start at 1"));
                }
                (n.trim(), Some(k))
            }
            None => (head, None),
        };
        let kind = match name {
            "hang" => FaultKind::Hang,
            "device-lost" => FaultKind::DeviceLost,
            "alloc" => FaultKind::Alloc,
            "write" => FaultKind::Write,
            "write-hang" => FaultKind::WriteHang,
            _ => return Err(format!("'{item}': unknown fault '{name}' (hang@K, device-lost@K, alloc, write@K, write-hang@K)")),
        };
        let at = match (kind, at) {
            (FaultKind::Alloc, None) => 0,
            (FaultKind::Alloc, Some(_)) => return Err(format!("'{item}': alloc takes no count")),
            (_, Some(k)) => k,
            (_, None) => return Err(format!("'{item}': '{name}' needs a count: {name}@K")),
        };
        out.push(Fault { kind, at, graph, file });
    }
    Ok(out)
}

/// The faults `DSTYLE_FAULT` names (read once per process). A value that does not parse
/// is reported once on stderr and injects nothing.
pub fn active() -> &'static [Fault] {
    static F: OnceLock<Vec<Fault>> = OnceLock::new();
    F.get_or_init(|| match std::env::var(FAULT_ENV) {
        Ok(v) if !v.trim().is_empty() => match parse(&v) {
            Ok(f) => f,
            Err(e) => {
                eprintln!("{FAULT_ENV}={v}: {e}; no fault injected");
                vec![]
            }
        },
        _ => vec![],
    })
}

/// Whether a device fault of `kind` hits replay `replay` (from 1) of graph `graph`.
pub(crate) fn replay_fault(kind: FaultKind, graph: &str, replay: u64) -> bool {
    active().iter().any(|f| f.kind == kind && f.graph == graph && f.at == replay)
}

/// Whether the build of graph `graph` must fail its allocation.
pub(crate) fn alloc_fault(graph: &str) -> bool {
    active().iter().any(|f| f.kind == FaultKind::Alloc && f.graph == graph)
}

/// Counts one file write (of a file named `name`) and says which write fault hits it:
/// `(kind, what)` with `what` the fault as written (`write@3`). Called by the atomic
/// writer for every file it writes.
pub fn next_write_fault(name: &str) -> Option<(FaultKind, String)> {
    static WRITES: AtomicU64 = AtomicU64::new(0);
    static NAMED_DONE: std::sync::Mutex<Vec<String>> = std::sync::Mutex::new(Vec::new());
    let faults = active();
    if !faults.iter().any(|f| matches!(f.kind, FaultKind::Write | FaultKind::WriteHang)) {
        return None;
    }
    let n = WRITES.fetch_add(1, Ordering::SeqCst) + 1;
    for f in faults.iter().filter(|f| matches!(f.kind, FaultKind::Write | FaultKind::WriteHang)) {
        let label = if f.kind == FaultKind::Write { "write" } else { "write-hang" };
        let hit = match &f.file {
            Some(file) if file == name => {
                let mut done = NAMED_DONE.lock().unwrap();
                let key = format!("{label}@{file}");
                !done.contains(&key) && {
                    done.push(key);
                    true
                }
            }
            Some(_) => false,
            None => f.at == n,
        };
        if hit {
            return Some((f.kind, format!("{label}@{}", f.file.clone().unwrap_or_else(|| n.to_string()))));
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_documented_forms() {
        let f = parse("hang@3, device-lost@2:setup.style,alloc,write@7").unwrap();
        assert_eq!(f[0], Fault { kind: FaultKind::Hang, at: 3, graph: "iteration".into(), file: None });
        assert_eq!(f[1], Fault { kind: FaultKind::DeviceLost, at: 2, graph: "setup.style".into(), file: None });
        assert_eq!(f[2], Fault { kind: FaultKind::Alloc, at: 0, graph: "iteration".into(), file: None });
        assert_eq!(f[3], Fault { kind: FaultKind::Write, at: 7, graph: "iteration".into(), file: None });
        let f = parse("write-hang@run.json").unwrap();
        assert_eq!(f[0], Fault { kind: FaultKind::WriteHang, at: 0, graph: "iteration".into(), file: Some("run.json".into()) });
        for bad in ["hang", "hang@0", "hang@x", "melt@1", "alloc@2", "write@1:"] {
            assert!(parse(bad).is_err(), "{bad} must not parse");
        }
    }
}
