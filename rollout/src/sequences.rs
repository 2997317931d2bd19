//! How a rollout is cut into the sequences the recurrent update replays.

/// Cuts each env's column of rows `t * envs + e` into sequences that begin at episode starts and
/// are at most `seq` long, so no sequence crosses an episode boundary. A column is cut the same
/// way whatever the other columns hold, so a worker that hosts some of the envs finds the same
/// sequence starts in its columns as the learner does in the whole batch.
pub fn sequences(starts: &[bool], steps: usize, envs: usize, seq: usize) -> Vec<Vec<usize>> {
    let mut chunks = Vec::new();
    for e in 0..envs {
        let mut cur: Vec<usize> = Vec::new();
        for t in 0..steps {
            let row = t * envs + e;
            if !cur.is_empty() && (starts[row] || cur.len() == seq) {
                chunks.push(std::mem::take(&mut cur));
            }
            cur.push(row);
        }
        if !cur.is_empty() {
            chunks.push(cur);
        }
    }
    chunks
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sequences_start_at_episode_starts() {
        // Two envs, rows t * 2 + e. Env 0 starts episodes at t=0 and t=3, env 1 only at t=0.
        let mut starts = vec![false; 14];
        starts[0] = true;
        starts[1] = true;
        starts[6] = true;
        let ch = sequences(&starts, 7, 2, 2);
        assert_eq!(
            ch,
            vec![
                vec![0, 2],
                vec![4],
                vec![6, 8],
                vec![10, 12],
                vec![1, 3],
                vec![5, 7],
                vec![9, 11],
                vec![13]
            ]
        );
    }
}
