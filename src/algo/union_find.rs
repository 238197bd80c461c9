//! A compact disjoint-set forest over `u32` ids: path halving, smaller root wins.
//!
//! "Smaller root wins" makes the representative of a set independent of the order of unions'
//! arguments, which keeps local labelling deterministic without a rank array.

#[derive(Debug, Clone, Default)]
pub struct UnionFind {
    parent: Vec<u32>,
}

impl UnionFind {
    pub fn new() -> Self {
        Self::default()
    }
    pub fn with_len(n: usize) -> Self {
        UnionFind {
            parent: (0..n as u32).collect(),
        }
    }
    pub fn len(&self) -> usize {
        self.parent.len()
    }
    pub fn is_empty(&self) -> bool {
        self.parent.is_empty()
    }
    /// Adds a singleton set and returns its id.
    pub fn push(&mut self) -> u32 {
        let id = self.parent.len() as u32;
        self.parent.push(id);
        id
    }
    /// Adds `n` singleton sets; returns the id of the first.
    pub fn extend(&mut self, n: usize) -> u32 {
        let first = self.parent.len() as u32;
        self.parent.extend(first..first + n as u32);
        first
    }
    pub fn find(&mut self, mut x: u32) -> u32 {
        while self.parent[x as usize] != x {
            let grand = self.parent[self.parent[x as usize] as usize];
            self.parent[x as usize] = grand;
            x = grand;
        }
        x
    }
    /// Merges the sets of `a` and `b`. Returns `Some((kept_root, absorbed_root))` when they were
    /// different sets, so callers can merge per-set data; `None` when already joined.
    pub fn union(&mut self, a: u32, b: u32) -> Option<(u32, u32)> {
        let ra = self.find(a);
        let rb = self.find(b);
        if ra == rb {
            return None;
        }
        let (keep, gone) = if ra < rb { (ra, rb) } else { (rb, ra) };
        self.parent[gone as usize] = keep;
        Some((keep, gone))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn agrees_with_naive_partition(n in 1usize..40, pairs in proptest::collection::vec((0u32..40, 0u32..40), 0..60)) {
            let mut uf = UnionFind::with_len(n);
            // Naive oracle: a set id per element, relabelled on every union.
            let mut set: Vec<usize> = (0..n).collect();
            for (a, b) in pairs {
                let (a, b) = (a % n as u32, b % n as u32);
                uf.union(a, b);
                let (sa, sb) = (set[a as usize], set[b as usize]);
                for s in set.iter_mut() { if *s == sb { *s = sa; } }
            }
            for i in 0..n as u32 {
                for j in 0..n as u32 {
                    prop_assert_eq!(uf.find(i) == uf.find(j), set[i as usize] == set[j as usize]);
                }
            }
        }
    }
}
