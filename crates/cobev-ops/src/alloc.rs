//! Fallible buffers for the kernels' outputs: a failed allocation is an error that says how
//! much was asked for, not the process abort `vec!` gives. (Configs are bounded before any
//! kernel runs, `cobev_model::config::memory`; this catches what slips past the estimate.)

use candle_core::{Error, Result};

/// `n` copies of `value`, or an error naming the size.
pub fn filled<T: Clone>(n: usize, value: T) -> Result<Vec<T>> {
    let mut v = Vec::new();
    v.try_reserve_exact(n).map_err(|_| {
        Error::Msg(format!(
            "cannot allocate {n} values ({:.2} GiB) for a kernel output",
            (n as f64) * std::mem::size_of::<T>() as f64 / (1u64 << 30) as f64
        ))
    })?;
    v.resize(n, value);
    Ok(v)
}

#[cfg(test)]
mod tests {
    #[test]
    fn an_impossible_size_is_an_error() {
        let e = super::filled(usize::MAX / 2, 0f32).unwrap_err().to_string();
        assert!(e.contains("cannot allocate") && e.contains("GiB"), "{e}");
        assert_eq!(super::filled(3, 1u8).unwrap(), vec![1, 1, 1]);
    }
}
