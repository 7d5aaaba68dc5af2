//! Where parameters come from while the network is assembled.
//!
//! The network's constructors ask a [`ParamSource`] for every tensor by its
//! checkpoint name and expected shape. The same constructors therefore define
//! both the expected key list (via [`ShapeRecorder`]) and the loaded model.

/// Supplies one parameter per request.
pub trait ParamSource {
    type Param;
    fn param(&mut self, name: &str, shape: &[usize]) -> Result<Self::Param, MissingParam>;
}

/// A parameter the source could not supply.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("parameter {name} {shape:?} could not be loaded: {reason}")]
pub struct MissingParam {
    pub name: String,
    pub shape: Vec<usize>,
    pub reason: String,
}

pub type LoadResult<T> = Result<T, MissingParam>;

/// Builds a fixed-size array from a fallible function of the index.
pub fn try_array<T, const N: usize>(
    mut f: impl FnMut(usize) -> Result<T, MissingParam>,
) -> Result<[T; N], MissingParam> {
    let mut items = Vec::with_capacity(N);
    for i in 0..N {
        items.push(f(i)?);
    }
    items.try_into().map_err(|_| MissingParam {
        name: String::new(),
        shape: vec![],
        reason: "array length".into(),
    })
}

/// Records every requested name and shape; produces no tensors.
#[derive(Debug, Default)]
pub struct ShapeRecorder {
    pub requested: Vec<(String, Vec<usize>)>,
}

impl ParamSource for ShapeRecorder {
    type Param = ();
    fn param(&mut self, name: &str, shape: &[usize]) -> Result<(), MissingParam> {
        self.requested.push((name.to_string(), shape.to_vec()));
        Ok(())
    }
}

/// A name prefix, joined with `.` like the checkpoint's module tree.
#[derive(Clone, Debug)]
pub struct Prefix(pub String);

impl Prefix {
    pub fn root(name: &str) -> Self {
        Self(name.to_string())
    }
    pub fn at(&self, child: impl std::fmt::Display) -> Self {
        if self.0.is_empty() {
            Self(child.to_string())
        } else {
            Self(format!("{}.{child}", self.0))
        }
    }
    pub fn key(&self, leaf: &str) -> String {
        self.at(leaf).0
    }
}
