//! What the whole-batch rollout (`rollout`) and the split one (`parts`) do alike per row:
//! the flat forward of a batch of raw rows, the action `mu + sigma z` of a row with its
//! log-std, and which ended episodes are bootstrapped.

/// The log-std of one rollout row: the policy's shared one (with its `exp`), or the row's own.
#[derive(Clone, Copy)]
pub(super) enum RowStd<'a> {
    Shared { log_std: &'a [f32], std: &'a [f32] },
    Own(&'a [f32]),
}

/// Row `i`'s log-std: its own where `row_ls (rows, a)` holds one per row, else the shared
/// `log_std (a,)` with `std = exp(log_std)`.
pub(super) fn row_log_std<'a>(
    row_ls: &'a [f32],
    log_std: &'a [f32],
    std: &'a [f32],
    i: usize,
) -> RowStd<'a> {
    let ad = log_std.len();
    if row_ls.is_empty() {
        RowStd::Shared { log_std, std }
    } else {
        RowStd::Own(&row_ls[i * ad..(i + 1) * ad])
    }
}

/// One row's action `a = mu + sigma z` into `out`; returns the row's log-std.
pub(super) fn sample_row<'a>(mean: &[f32], z: &[f32], s: RowStd<'a>, out: &mut [f32]) -> &'a [f32] {
    match s {
        RowStd::Shared { log_std, std } => {
            for ((a, (&m, &z)), &sd) in out.iter_mut().zip(mean.iter().zip(z)).zip(std) {
                *a = m + sd * z;
            }
            log_std
        }
        RowStd::Own(ls) => {
            for ((a, (&m, &z)), &l) in out.iter_mut().zip(mean.iter().zip(z)).zip(ls) {
                *a = m + l.exp() * z;
            }
            ls
        }
    }
}

/// Prepares `rows` raw rows for `net` and runs its forward; the outputs land in `out`.
pub(super) fn flat_forward(
    net: &policies::flat::FlatNet,
    obs: &[f32],
    cond: &[f32],
    rows: usize,
    inp: &mut policies::flat::FlatInputs,
    ws: &mut policies::flat::FlatWorkspace,
    out: &mut Vec<f32>,
) {
    net.prepare(obs, cond, rows, inp);
    let y = net.forward(inp, ws);
    out.clear();
    out.extend_from_slice(y);
}

/// The envs whose episode was cut short by a time limit rather than ended by a terminal state:
/// their return is bootstrapped from the value of their final observation.
pub(super) fn bootstrapped_rows(truncated: &[bool], terminated: &[bool]) -> Vec<usize> {
    (0..truncated.len())
        .filter(|&i| truncated[i] && !terminated[i])
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_truncated_unterminated_rows_are_bootstrapped() {
        let trunc = [true, true, false, false, true];
        let term = [false, true, true, false, false];
        assert_eq!(bootstrapped_rows(&trunc, &term), vec![0, 4]);
        assert!(bootstrapped_rows(&[], &[]).is_empty());
    }
}
