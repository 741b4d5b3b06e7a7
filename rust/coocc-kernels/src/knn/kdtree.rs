//! kiddo's immutable KD-tree, one tree per batch element.
//!
//! kiddo's own distances may differ from [`distance`] in the last bit, and a fixed-size
//! query may cut a group of equally distant refs at an arbitrary member. So the tree only
//! proposes candidates: we ask for `k + 1` within a slightly enlarged radius, rescore them
//! with [`distance`], and when the `(k+1)`-th candidate cannot be told apart from the
//! `k`-th (a tie, common on voxel grids) we collect every ref within that distance.

use std::num::NonZero;

use kiddo::immutable::float::kdtree::ImmutableKdTree;
use kiddo::SquaredEuclidean;
use rayon::prelude::*;

use super::{distance, for_each_query, num_batches, BatchGroups, Neighbours, Problem, TopK};

type Tree = ImmutableKdTree<f32, u32, 3, 32>;

/// Relative slack between kiddo's squared distances and ours.
const SLACK: f32 = 1e-5;

#[inline]
fn widened_sq(d: f32) -> f32 {
    let w = d * (1.0 + SLACK) + f32::MIN_POSITIVE;
    w * w
}

struct BatchTree {
    tree: Option<Tree>,
    members: Vec<u32>,
}

pub fn search(p: &Problem) -> Neighbours {
    let groups = BatchGroups::new(p.refs.len(), p.ref_batch, num_batches(p));
    let trees: Vec<BatchTree> = (0..groups.start.len() - 1)
        .into_par_iter()
        .map(|b| {
            let members = groups.members(b).to_vec();
            let pts: Vec<[f32; 3]> = members.iter().map(|&r| p.refs[r as usize]).collect();
            let tree = (!pts.is_empty()).then(|| Tree::new_from_slice(&pts));
            BatchTree { tree, members }
        })
        .collect();
    let k = p.k;
    for_each_query(p.queries.len(), k, p.radius, |q, top| {
        let b = p.query_batch.map_or(0, |b| b[q] as usize);
        let Some(bt) = trees.get(b) else { return };
        let Some(tree) = &bt.tree else { return };
        query_one(tree, &bt.members, p, &p.queries[q], top);
    })
}

fn query_one(tree: &Tree, members: &[u32], p: &Problem, query: &[f32; 3], top: &mut TopK) {
    let want = NonZero::new(p.k + 1).expect("k + 1 > 0");
    let found = tree.nearest_n_within::<SquaredEuclidean>(query, widened_sq(p.radius), want, false);
    let mut scored: Vec<(f32, i64)> = found
        .iter()
        .map(|nn| {
            let r = members[nn.item as usize];
            (distance(query, &p.refs[r as usize]), r as i64)
        })
        .collect();
    if found.len() <= p.k {
        // Fewer than k + 1 refs inside the widened ball: we have all of them.
        for (d, r) in scored {
            top.offer(d, r);
        }
        return;
    }
    scored.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let kth = scored[p.k - 1].0;
    let next = scored[p.k].0;
    if next > kth * (1.0 + 4.0 * SLACK) + f32::MIN_POSITIVE {
        // The k-th is clearly closer than anything not returned.
        for &(d, r) in &scored[..p.k] {
            top.offer(d, r);
        }
        return;
    }
    // A tie (or near tie) at the k-th place: take every ref within that distance.
    for nn in tree.within_unsorted::<SquaredEuclidean>(query, widened_sq(next)) {
        let r = members[nn.item as usize];
        top.offer(distance(query, &p.refs[r as usize]), r as i64);
    }
}
