//! The one error type of the crate: every kernel validates its shapes before it writes anything.

use std::fmt;

/// Why a kernel refused its arguments. Each variant names the offending argument, so a caller
/// wrapping tensors can report which tensor had the wrong shape. A kernel that returns an error
/// has not written to any of its outputs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum KernelError {
    /// A contiguous buffer does not hold exactly the number of elements its shape implies.
    Length {
        /// The argument, e.g. `"x"` or `"shift_table"`.
        name: &'static str,
        /// Elements implied by the other arguments.
        expected: usize,
        /// Elements in the slice.
        actual: usize,
    },
    /// A strided buffer is too short for its last row.
    TooShort {
        /// The argument, e.g. `"q"` or `"blocks[3].k"`.
        name: String,
        /// Elements needed: `(rows - 1) * row_stride + used_width`.
        needed: usize,
        /// Elements in the slice.
        actual: usize,
    },
    /// A row stride is smaller than the part of the row the kernel uses.
    Stride {
        /// The argument whose stride is wrong, e.g. `"out_row_stride"`.
        name: String,
        /// The stride given.
        stride: usize,
        /// The smallest stride that fits the row (`heads * head_dim` or `width`).
        min: usize,
    },
    /// A dimension that must be positive (or even, for RoPE) is not.
    Dim {
        /// The argument, e.g. `"head_dim"`.
        name: &'static str,
        /// Its value.
        value: usize,
        /// What it must be.
        requirement: &'static str,
    },
    /// A `row_group` entry points past the end of its tables.
    Group {
        /// The row whose group is out of range.
        row: usize,
        /// The group index found.
        group: u32,
        /// The number of groups the tables hold.
        groups: usize,
    },
    /// A scalar parameter is out of its domain (e.g. a negative or NaN `eps`).
    Param {
        /// The argument, e.g. `"eps"`.
        name: &'static str,
        /// What it must be.
        requirement: &'static str,
    },
    /// Attention over zero keys: the softmax of an empty set is undefined.
    NoKeys,
    /// A pre-packed operand was packed for other dimensions than the call uses.
    Mismatch {
        /// The argument and its dimension, e.g. `"jobs[0].segments[2].heads"`.
        name: String,
        /// The call's value.
        expected: usize,
        /// The packed operand's value.
        actual: usize,
    },
    /// A shape product overflows `usize`.
    Overflow {
        /// The argument whose size overflowed.
        name: &'static str,
    },
}

impl fmt::Display for KernelError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            KernelError::Length {
                name,
                expected,
                actual,
            } => write!(
                f,
                "`{name}` has {actual} elements, its shape needs exactly {expected}"
            ),
            KernelError::TooShort {
                name,
                needed,
                actual,
            } => write!(
                f,
                "`{name}` has {actual} elements, its rows and stride need at least {needed}"
            ),
            KernelError::Stride { name, stride, min } => write!(
                f,
                "`{name}` is {stride}, smaller than the {min} elements each row uses"
            ),
            KernelError::Dim {
                name,
                value,
                requirement,
            } => write!(f, "`{name}` is {value}, it must be {requirement}"),
            KernelError::Group { row, group, groups } => write!(
                f,
                "`row_group[{row}]` is {group}, the tables hold only {groups} groups"
            ),
            KernelError::Param { name, requirement } => {
                write!(f, "`{name}` must be {requirement}")
            }
            KernelError::NoKeys => write!(f, "attention over zero keys (all `blocks` are empty)"),
            KernelError::Mismatch {
                name,
                expected,
                actual,
            } => write!(f, "`{name}` is {actual}, the call needs {expected}"),
            KernelError::Overflow { name } => write!(f, "the size of `{name}` overflows usize"),
        }
    }
}

impl std::error::Error for KernelError {}

/// `a * b`, or an overflow error naming `name`.
pub(crate) fn mul(a: usize, b: usize, name: &'static str) -> Result<usize, KernelError> {
    a.checked_mul(b).ok_or(KernelError::Overflow { name })
}

/// Checks that a contiguous buffer holds exactly `expected` elements.
pub(crate) fn exact(name: &'static str, actual: usize, expected: usize) -> Result<(), KernelError> {
    if actual == expected {
        Ok(())
    } else {
        Err(KernelError::Length {
            name,
            expected,
            actual,
        })
    }
}

/// Checks a strided buffer of `rows` rows, each using `width` elements, `stride` apart.
pub(crate) fn strided(
    name: impl Fn() -> String,
    stride_name: impl Fn() -> String,
    actual: usize,
    rows: usize,
    stride: usize,
    width: usize,
) -> Result<(), KernelError> {
    if stride < width {
        return Err(KernelError::Stride {
            name: stride_name(),
            stride,
            min: width,
        });
    }
    if rows == 0 {
        return Ok(());
    }
    let needed = (rows - 1)
        .checked_mul(stride)
        .and_then(|v| v.checked_add(width))
        .ok_or(KernelError::Overflow { name: "rows" })?;
    if actual < needed {
        return Err(KernelError::TooShort {
            name: name(),
            needed,
            actual,
        });
    }
    Ok(())
}

/// Checks that a dimension is positive.
pub(crate) fn positive(name: &'static str, value: usize) -> Result<(), KernelError> {
    if value == 0 {
        Err(KernelError::Dim {
            name,
            value,
            requirement: "positive",
        })
    } else {
        Ok(())
    }
}

/// Checks a normalisation epsilon: finite and not negative.
pub(crate) fn check_eps(eps: f32) -> Result<(), KernelError> {
    if eps.is_finite() && eps >= 0.0 {
        Ok(())
    } else {
        Err(KernelError::Param {
            name: "eps",
            requirement: "finite and >= 0",
        })
    }
}
