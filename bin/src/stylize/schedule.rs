//! The view schedule of a run (docs/method.md §5): which N cameras each iteration renders.
//! The whole schedule is computed on the host when the run starts and lives in a GPU
//! buffer; the recorded iteration picks its row by the device's iteration counter.
use crate::scene::Camera;

/// How the N views of an iteration are chosen (`--view-order`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ViewOrder {
    /// The next N cameras in file order, cycling (the default).
    Sequential,
    /// The cameras in a seeded random order, reshuffled after each pass, N at a time.
    Shuffle,
    /// Anchors cycle in file order; each takes its N−1 nearest cameras (by centre).
    Neighbors,
}

/// A small seeded generator (SplitMix64) for the shuffle order and the run's seeds:
/// the same seed gives the same schedule on every machine.
#[derive(Debug, Clone)]
pub struct SplitMix(pub u64);

impl SplitMix {
    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    /// Uniform in 0..n.
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
}

/// `iters` rows of `views` camera indices (row-major), all distinct within a row.
pub fn make_schedule(cameras: &[Camera], views: usize, iters: usize, order: ViewOrder, seed: u64) -> Vec<u32> {
    let c = cameras.len();
    assert!(views >= 1 && views <= c, "views must be 1..=cameras");
    let mut out = Vec::with_capacity(iters * views);
    match order {
        ViewOrder::Sequential => {
            for it in 0..iters {
                out.extend((0..views).map(|s| ((it * views + s) % c) as u32));
            }
        }
        ViewOrder::Shuffle => {
            let mut rng = SplitMix(seed ^ 0x5eed_0f7e_3a00_u64);
            let mut perm: Vec<usize> = (0..c).collect();
            let mut pos = c;
            for _ in 0..iters {
                let mut row: Vec<u32> = vec![];
                while row.len() < views {
                    if pos == c {
                        for i in (1..c).rev() {
                            perm.swap(i, rng.below(i + 1));
                        }
                        pos = 0;
                    }
                    let cam = perm[pos] as u32;
                    pos += 1;
                    if !row.contains(&cam) {
                        row.push(cam);
                    }
                }
                out.extend(row);
            }
        }
        ViewOrder::Neighbors => {
            for it in 0..iters {
                let a = it % c;
                let pa = cameras[a].position;
                let mut others: Vec<(f64, usize)> = (0..c)
                    .filter(|&j| j != a)
                    .map(|j| {
                        let p = cameras[j].position;
                        ((p[0] - pa[0]).powi(2) + (p[1] - pa[1]).powi(2) + (p[2] - pa[2]).powi(2), j)
                    })
                    .collect();
                others.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
                out.push(a as u32);
                out.extend(others.iter().take(views - 1).map(|o| o.1 as u32));
            }
        }
    }
    out
}
