//! Brute force: every query against every ref of its batch. The reference the other
//! backends are tested against, and a baseline in the benchmarks.

use super::{for_each_query, num_batches, squared_distance, BatchGroups, Neighbours, Problem};

pub fn search(p: &Problem) -> Neighbours {
    let groups = BatchGroups::new(p.refs.len(), p.ref_batch, num_batches(p));
    for_each_query(p.queries.len(), p.k, p.radius, |q, top| {
        let b = p.query_batch.map_or(0, |b| b[q] as usize);
        let query = &p.queries[q];
        for &r in groups.members(b) {
            top.offer_squared(squared_distance(query, &p.refs[r as usize]), r as i64);
        }
    })
}
