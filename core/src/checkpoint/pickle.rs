//! A small, non-executing pickle VM for the `data.pkl` of a `torch.save` archive.
//!
//! It understands just the opcodes a state-dict pickle uses (protocol 2, plus the
//! few protocol-4 ones newer writers emit) and a fixed set of globals, which it
//! never calls: `_rebuild_tensor_v2` becomes a [`TensorSpec`] that the archive
//! reader later fills from the storage entries. Every container lives in an arena
//! owned by the VM, so memory is linear in the pickle's length and no reference
//! cycles can form.

use std::collections::HashMap;
use std::rc::Rc;

use super::CheckpointError;
use super::dtype::Elem;

/// The element type a storage class names.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum StorageType {
    Float(Elem),
    /// A storage class that is legitimate in torch but not loadable here,
    /// kept so the error can name the tensor: the dtype's name.
    Unsupported(&'static str),
}

/// One `persistent_load` record: which archive entry holds the elements.
#[derive(Debug)]
pub(super) struct StorageRef {
    pub ty: StorageType,
    pub key: String,
    pub numel: usize,
}

/// A tensor as `_rebuild_tensor_v2` describes it: a strided view into a storage.
#[derive(Debug)]
pub(super) struct TensorSpec {
    pub storage: Rc<StorageRef>,
    pub offset: usize,
    pub size: Vec<usize>,
    pub stride: Vec<usize>,
}

/// Runs the pickle and returns the `state_dict` entries, in pickle order.
pub(super) fn read_state_dict(
    pkl: &[u8],
) -> Result<Vec<(String, Rc<TensorSpec>)>, CheckpointError> {
    let mut vm = Vm::new(pkl);
    let top = vm.run()?;
    vm.state_dict(&top)
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Global {
    OrderedDict,
    RebuildTensorV2,
    RebuildParameter,
    Storage(StorageType),
}

/// A pickled value. Only what tensor rebuilding reads is kept: the contents of
/// bools (`requires_grad`), floats and byte strings are never needed.
#[derive(Clone, Debug)]
enum Value {
    None,
    Bool,
    Int(i64),
    Float,
    Str(Rc<str>),
    Bytes,
    Tuple(Rc<[Value]>),
    /// Index into `Vm::lists`.
    List(usize),
    /// Index into `Vm::dicts` (a dict or an OrderedDict).
    Dict(usize),
    Global(Global),
    Storage(Rc<StorageRef>),
    Tensor(Rc<TensorSpec>),
}

impl Value {
    fn kind(&self) -> &'static str {
        match self {
            Value::None => "None",
            Value::Bool => "bool",
            Value::Int(_) => "int",
            Value::Float => "float",
            Value::Str(_) => "str",
            Value::Bytes => "bytes",
            Value::Tuple(_) => "tuple",
            Value::List(_) => "list",
            Value::Dict(_) => "dict",
            Value::Global(_) => "global",
            Value::Storage(_) => "storage",
            Value::Tensor(_) => "tensor",
        }
    }
}

/// The opcodes understood (names as in CPython's `pickletools`).
mod op {
    pub const MARK: u8 = b'(';
    pub const STOP: u8 = b'.';
    pub const BINFLOAT: u8 = b'G';
    pub const BININT: u8 = b'J';
    pub const BININT1: u8 = b'K';
    pub const BININT2: u8 = b'M';
    pub const NONE: u8 = b'N';
    pub const BINPERSID: u8 = b'Q';
    pub const REDUCE: u8 = b'R';
    pub const BINSTRING: u8 = b'T';
    pub const SHORT_BINSTRING: u8 = b'U';
    pub const BINUNICODE: u8 = b'X';
    pub const APPEND: u8 = b'a';
    pub const BUILD: u8 = b'b';
    pub const GLOBAL: u8 = b'c';
    pub const DICT: u8 = b'd';
    pub const EMPTY_DICT: u8 = b'}';
    pub const APPENDS: u8 = b'e';
    pub const BINGET: u8 = b'h';
    pub const LONG_BINGET: u8 = b'j';
    pub const EMPTY_LIST: u8 = b']';
    pub const BINPUT: u8 = b'q';
    pub const LONG_BINPUT: u8 = b'r';
    pub const SETITEM: u8 = b's';
    pub const TUPLE: u8 = b't';
    pub const EMPTY_TUPLE: u8 = b')';
    pub const SETITEMS: u8 = b'u';
    pub const PROTO: u8 = 0x80;
    pub const TUPLE1: u8 = 0x85;
    pub const TUPLE2: u8 = 0x86;
    pub const TUPLE3: u8 = 0x87;
    pub const NEWTRUE: u8 = 0x88;
    pub const NEWFALSE: u8 = 0x89;
    pub const LONG1: u8 = 0x8a;
    pub const SHORT_BINUNICODE: u8 = 0x8c;
    pub const BINUNICODE8: u8 = 0x8d;
    pub const STACK_GLOBAL: u8 = 0x93;
    pub const MEMOIZE: u8 = 0x94;
    pub const FRAME: u8 = 0x95;
}

struct Vm<'a> {
    data: &'a [u8],
    pos: usize,
    /// Where the opcode being executed starts, for error messages.
    op_at: usize,
    stack: Vec<Value>,
    /// Stacks saved by MARK (CPython's metastack).
    marks: Vec<Vec<Value>>,
    memo: HashMap<u32, Value>,
    lists: Vec<Vec<Value>>,
    dicts: Vec<Vec<(Value, Value)>>,
}

type Res<T> = Result<T, CheckpointError>;

impl<'a> Vm<'a> {
    fn new(data: &'a [u8]) -> Self {
        Self {
            data,
            pos: 0,
            op_at: 0,
            stack: Vec::new(),
            marks: Vec::new(),
            memo: HashMap::new(),
            lists: Vec::new(),
            dicts: Vec::new(),
        }
    }

    fn err(&self, reason: impl Into<String>) -> CheckpointError {
        CheckpointError::Pickle {
            offset: self.op_at,
            reason: reason.into(),
        }
    }

    fn run(&mut self) -> Res<Value> {
        loop {
            self.op_at = self.pos;
            let Some(&code) = self.data.get(self.pos) else {
                return Err(self.err("the pickle ends without a STOP opcode"));
            };
            self.pos += 1;
            if code == op::STOP {
                return self.pop();
            }
            self.step(code)?;
        }
    }

    fn step(&mut self, code: u8) -> Res<()> {
        match code {
            op::PROTO => {
                let version = self.take_u8()?;
                if version > 5 {
                    return Err(self.err(format!("unknown pickle protocol {version}")));
                }
            }
            op::FRAME => {
                self.take(8)?; // framing is only a read-ahead hint
            }
            op::MARK => self.marks.push(std::mem::take(&mut self.stack)),
            op::NONE => self.stack.push(Value::None),
            op::NEWTRUE | op::NEWFALSE => self.stack.push(Value::Bool),
            op::BININT1 => {
                let v = self.take_u8()?;
                self.stack.push(Value::Int(i64::from(v)));
            }
            op::BININT2 => {
                let v = u16::from_le_bytes(self.take_array()?);
                self.stack.push(Value::Int(i64::from(v)));
            }
            op::BININT => {
                let v = i32::from_le_bytes(self.take_array()?);
                self.stack.push(Value::Int(i64::from(v)));
            }
            op::LONG1 => {
                let n = usize::from(self.take_u8()?);
                let v = self.long(n)?;
                self.stack.push(Value::Int(v));
            }
            op::BINFLOAT => {
                self.take(8)?;
                self.stack.push(Value::Float);
            }
            op::SHORT_BINUNICODE => {
                let n = usize::from(self.take_u8()?);
                self.unicode(n)?;
            }
            op::BINUNICODE => {
                let n = u32::from_le_bytes(self.take_array()?);
                self.unicode(self.length(u64::from(n))?)?;
            }
            op::BINUNICODE8 => {
                let n = u64::from_le_bytes(self.take_array()?);
                self.unicode(self.length(n)?)?;
            }
            op::SHORT_BINSTRING => {
                let n = usize::from(self.take_u8()?);
                self.string(n)?;
            }
            op::BINSTRING => {
                let n = i32::from_le_bytes(self.take_array()?);
                let n = u64::try_from(n).map_err(|_| self.err("negative string length"))?;
                self.string(self.length(n)?)?;
            }
            op::EMPTY_TUPLE => self.stack.push(Value::Tuple(Rc::from([]))),
            op::TUPLE => {
                let items = self.pop_mark()?;
                self.stack.push(Value::Tuple(items.into()));
            }
            op::TUPLE1 | op::TUPLE2 | op::TUPLE3 => {
                let n = usize::from(code - op::TUPLE1) + 1;
                let at = self
                    .stack
                    .len()
                    .checked_sub(n)
                    .ok_or_else(|| self.err(format!("TUPLE{n} needs {n} stack items")))?;
                let items: Rc<[Value]> = self.stack.drain(at..).collect();
                self.stack.push(Value::Tuple(items));
            }
            op::EMPTY_LIST => {
                self.lists.push(Vec::new());
                self.stack.push(Value::List(self.lists.len() - 1));
            }
            op::APPEND => {
                let v = self.pop()?;
                let list = self.top_list()?;
                self.lists[list].push(v);
            }
            op::APPENDS => {
                let items = self.pop_mark()?;
                let list = self.top_list()?;
                self.lists[list].extend(items);
            }
            op::EMPTY_DICT => self.new_dict(Vec::new()),
            op::DICT => {
                let items = self.pop_mark()?;
                let pairs = self.pairs(items)?;
                self.new_dict(pairs);
            }
            op::SETITEM => {
                let v = self.pop()?;
                let k = self.pop()?;
                let dict = self.top_dict()?;
                self.dicts[dict].push((k, v));
            }
            op::SETITEMS => {
                let items = self.pop_mark()?;
                let pairs = self.pairs(items)?;
                let dict = self.top_dict()?;
                self.dicts[dict].extend(pairs);
            }
            op::BINPUT => {
                let i = self.take_u8()?;
                self.memoize(u32::from(i))?;
            }
            op::LONG_BINPUT => {
                let i = u32::from_le_bytes(self.take_array()?);
                self.memoize(i)?;
            }
            op::MEMOIZE => {
                let i = u32::try_from(self.memo.len()).map_err(|_| self.err("memo is full"))?;
                self.memoize(i)?;
            }
            op::BINGET => {
                let i = self.take_u8()?;
                self.memo_get(u32::from(i))?;
            }
            op::LONG_BINGET => {
                let i = u32::from_le_bytes(self.take_array()?);
                self.memo_get(i)?;
            }
            op::GLOBAL => {
                let module = self.line()?;
                let name = self.line()?;
                let g = resolve_global(module, name)?;
                self.stack.push(Value::Global(g));
            }
            op::STACK_GLOBAL => {
                let name = self.pop()?;
                let module = self.pop()?;
                let (Value::Str(module), Value::Str(name)) = (module, name) else {
                    return Err(self.err("STACK_GLOBAL needs two strings"));
                };
                let g = resolve_global(&module, &name)?;
                self.stack.push(Value::Global(g));
            }
            op::REDUCE => {
                let args = self.pop()?;
                let callable = self.pop()?;
                let v = self.reduce(callable, args)?;
                self.stack.push(v);
            }
            op::BUILD => {
                // The state BUILD applies is the OrderedDict's `_metadata`
                // attribute (or similar): irrelevant to the tensors.
                self.pop()?;
                if self.stack.is_empty() {
                    return Err(self.err("BUILD without an object"));
                }
            }
            op::BINPERSID => {
                let pid = self.pop()?;
                let storage = self.persistent_load(pid)?;
                self.stack.push(Value::Storage(Rc::new(storage)));
            }
            other => return Err(self.err(format!("unsupported opcode {other:#04x}"))),
        }
        Ok(())
    }

    // --- reading arguments -------------------------------------------------

    fn take(&mut self, n: usize) -> Res<&'a [u8]> {
        let data = self.data;
        let end = self.pos.checked_add(n).filter(|&end| end <= data.len());
        let Some(end) = end else {
            return Err(self.err(format!(
                "the opcode needs {n} more bytes but the pickle has {} left",
                data.len() - self.pos
            )));
        };
        let bytes = &data[self.pos..end];
        self.pos = end;
        Ok(bytes)
    }

    fn take_array<const N: usize>(&mut self) -> Res<[u8; N]> {
        let bytes = self.take(N)?;
        let mut out = [0u8; N];
        out.copy_from_slice(bytes);
        Ok(out)
    }

    fn take_u8(&mut self) -> Res<u8> {
        Ok(self.take_array::<1>()?[0])
    }

    /// A declared length, refused before allocating when the pickle cannot hold it.
    fn length(&self, n: u64) -> Res<usize> {
        let left = self.data.len() - self.pos;
        usize::try_from(n)
            .ok()
            .filter(|&n| n <= left)
            .ok_or_else(|| self.err(format!("a length of {n} bytes exceeds the {left} left")))
    }

    /// A newline-terminated UTF-8 line (the arguments of GLOBAL).
    fn line(&mut self) -> Res<&'a str> {
        let rest = &self.data[self.pos..];
        let Some(n) = rest.iter().position(|&b| b == b'\n') else {
            return Err(self.err("GLOBAL argument is not newline-terminated"));
        };
        let line =
            std::str::from_utf8(&rest[..n]).map_err(|_| self.err("GLOBAL name is not UTF-8"))?;
        self.pos += n + 1;
        Ok(line)
    }

    fn long(&mut self, n: usize) -> Res<i64> {
        if n > 8 {
            return Err(self.err(format!("a {n}-byte integer is too large")));
        }
        let bytes = self.take(n)?;
        let Some(&last) = bytes.last() else {
            return Ok(0);
        };
        // Little-endian two's complement: sign-extend from the top byte.
        let mut buf = if last & 0x80 != 0 { [0xff; 8] } else { [0; 8] };
        buf[..n].copy_from_slice(bytes);
        Ok(i64::from_le_bytes(buf))
    }

    fn unicode(&mut self, n: usize) -> Res<()> {
        let bytes = self.take(n)?;
        let s = std::str::from_utf8(bytes).map_err(|_| self.err("string is not valid UTF-8"))?;
        self.stack.push(Value::Str(Rc::from(s)));
        Ok(())
    }

    /// Python 2 byte strings: text when they are UTF-8, else bytes.
    fn string(&mut self, n: usize) -> Res<()> {
        let bytes = self.take(n)?;
        let v = match std::str::from_utf8(bytes) {
            Ok(s) => Value::Str(Rc::from(s)),
            Err(_) => Value::Bytes,
        };
        self.stack.push(v);
        Ok(())
    }

    // --- the stack, memo and containers ------------------------------------

    fn pop(&mut self) -> Res<Value> {
        self.stack.pop().ok_or_else(|| self.err("stack underflow"))
    }

    fn pop_mark(&mut self) -> Res<Vec<Value>> {
        let below = self
            .marks
            .pop()
            .ok_or_else(|| self.err("no MARK on the stack"))?;
        Ok(std::mem::replace(&mut self.stack, below))
    }

    fn memoize(&mut self, i: u32) -> Res<()> {
        let top = self
            .stack
            .last()
            .ok_or_else(|| self.err("memoizing an empty stack"))?;
        self.memo.insert(i, top.clone());
        Ok(())
    }

    fn memo_get(&mut self, i: u32) -> Res<()> {
        let v = self
            .memo
            .get(&i)
            .ok_or_else(|| self.err(format!("memo entry {i} is unset")))?;
        self.stack.push(v.clone());
        Ok(())
    }

    fn new_dict(&mut self, pairs: Vec<(Value, Value)>) {
        self.dicts.push(pairs);
        self.stack.push(Value::Dict(self.dicts.len() - 1));
    }

    fn top_dict(&self) -> Res<usize> {
        match self.stack.last() {
            Some(Value::Dict(i)) => Ok(*i),
            Some(v) => Err(self.err(format!("setting an item on a {}", v.kind()))),
            None => Err(self.err("setting an item on an empty stack")),
        }
    }

    fn top_list(&self) -> Res<usize> {
        match self.stack.last() {
            Some(Value::List(i)) => Ok(*i),
            Some(v) => Err(self.err(format!("appending to a {}", v.kind()))),
            None => Err(self.err("appending to an empty stack")),
        }
    }

    fn pairs(&self, items: Vec<Value>) -> Res<Vec<(Value, Value)>> {
        if !items.len().is_multiple_of(2) {
            return Err(self.err("an odd number of items for key/value pairs"));
        }
        let mut it = items.into_iter();
        let mut pairs = Vec::with_capacity(it.len() / 2);
        while let (Some(k), Some(v)) = (it.next(), it.next()) {
            pairs.push((k, v));
        }
        Ok(pairs)
    }

    // --- the allowed calls -------------------------------------------------

    fn reduce(&mut self, callable: Value, args: Value) -> Res<Value> {
        let Value::Tuple(args) = args else {
            return Err(self.err(format!(
                "REDUCE arguments are a {}, not a tuple",
                args.kind()
            )));
        };
        match callable {
            Value::Global(Global::OrderedDict) if args.is_empty() => {
                self.dicts.push(Vec::new());
                Ok(Value::Dict(self.dicts.len() - 1))
            }
            Value::Global(Global::OrderedDict) => {
                Err(self.err("OrderedDict(...) with arguments is not supported"))
            }
            Value::Global(Global::RebuildTensorV2) => self.rebuild_tensor(&args),
            Value::Global(Global::RebuildParameter) => match args.first() {
                Some(Value::Tensor(t)) => Ok(Value::Tensor(Rc::clone(t))),
                _ => Err(self.err("_rebuild_parameter needs a tensor as first argument")),
            },
            Value::Global(Global::Storage(_)) => {
                Err(self.err("a storage class is called; storages come only from BINPERSID"))
            }
            other => Err(self.err(format!(
                "REDUCE on a {}, which is not callable",
                other.kind()
            ))),
        }
    }

    /// `_rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad,
    /// backward_hooks[, metadata])`.
    fn rebuild_tensor(&self, args: &[Value]) -> Res<Value> {
        let [storage, offset, size, stride, _requires_grad, _hooks, ..] = args else {
            return Err(self.err(format!(
                "_rebuild_tensor_v2 needs 6 arguments, got {}",
                args.len()
            )));
        };
        let Value::Storage(storage) = storage else {
            return Err(self.err(format!(
                "_rebuild_tensor_v2 storage is a {}",
                storage.kind()
            )));
        };
        if args.len() > 7 {
            return Err(self.err(format!(
                "_rebuild_tensor_v2 takes at most 7 arguments, got {}",
                args.len()
            )));
        }
        let offset = self.index(offset, "storage offset")?;
        let size = self.indices(size, "size")?;
        let stride = self.indices(stride, "stride")?;
        if size.len() != stride.len() {
            return Err(self.err(format!(
                "tensor size {size:?} and stride {stride:?} have different lengths"
            )));
        }
        Ok(Value::Tensor(Rc::new(TensorSpec {
            storage: Rc::clone(storage),
            offset,
            size,
            stride,
        })))
    }

    /// `persistent_load(("storage", StorageClass, key, location, numel))`.
    fn persistent_load(&self, pid: Value) -> Res<StorageRef> {
        let Value::Tuple(pid) = pid else {
            return Err(self.err(format!("persistent id is a {}, not a tuple", pid.kind())));
        };
        let [Value::Str(tag), class, key, _location, numel] = &pid[..] else {
            return Err(self.err("persistent id is not (\"storage\", class, key, location, numel)"));
        };
        if &**tag != "storage" {
            return Err(self.err(format!("unknown persistent id type {tag:?}")));
        }
        let Value::Global(Global::Storage(ty)) = class else {
            return Err(self.err(format!("storage class is a {}", class.kind())));
        };
        let key = match key {
            Value::Str(s) => s.to_string(),
            Value::Int(i) => i.to_string(),
            other => return Err(self.err(format!("storage key is a {}", other.kind()))),
        };
        let numel = self.index(numel, "storage numel")?;
        Ok(StorageRef {
            ty: *ty,
            key,
            numel,
        })
    }

    fn index(&self, v: &Value, what: &str) -> Res<usize> {
        match v {
            Value::Int(i) => {
                usize::try_from(*i).map_err(|_| self.err(format!("{what} {i} is negative")))
            }
            other => Err(self.err(format!("{what} is a {}, not an int", other.kind()))),
        }
    }

    fn indices(&self, v: &Value, what: &str) -> Res<Vec<usize>> {
        match v {
            Value::Tuple(items) => items.iter().map(|i| self.index(i, what)).collect(),
            other => Err(self.err(format!("tensor {what} is a {}, not a tuple", other.kind()))),
        }
    }

    // --- the result --------------------------------------------------------

    fn state_dict(&self, top: &Value) -> Res<Vec<(String, Rc<TensorSpec>)>> {
        let not = |reason: String| CheckpointError::NotACheckpoint { reason };
        let Value::Dict(top) = top else {
            return Err(not(format!(
                "the pickle holds a {}, not a {{\"state_dict\": ...}} dict",
                top.kind()
            )));
        };
        // Later items win, as in Python.
        let found = self.dicts[*top]
            .iter()
            .rev()
            .find(|(k, _)| matches!(k, Value::Str(s) if &**s == "state_dict"));
        let Some((_, sd)) = found else {
            return Err(not("the pickled dict has no \"state_dict\" key".into()));
        };
        let Value::Dict(sd) = sd else {
            return Err(not(format!(
                "\"state_dict\" is a {}, not a dict",
                sd.kind()
            )));
        };
        let mut out = Vec::with_capacity(self.dicts[*sd].len());
        for (k, v) in &self.dicts[*sd] {
            let Value::Str(name) = k else {
                return Err(not(format!(
                    "a state_dict key is a {}, not a string",
                    k.kind()
                )));
            };
            let Value::Tensor(t) = v else {
                return Err(not(format!(
                    "state_dict entry {name} is a {}, not a tensor",
                    v.kind()
                )));
            };
            out.push((name.to_string(), Rc::clone(t)));
        }
        Ok(out)
    }
}

/// The allow-list of globals. Anything else is refused outright.
fn resolve_global(module: &str, name: &str) -> Res<Global> {
    let g = match (module, name) {
        ("collections", "OrderedDict") => Global::OrderedDict,
        ("torch._utils", "_rebuild_tensor_v2") => Global::RebuildTensorV2,
        ("torch._utils", "_rebuild_parameter") => Global::RebuildParameter,
        ("torch", "FloatStorage") => Global::Storage(StorageType::Float(Elem::F32)),
        ("torch", "HalfStorage") => Global::Storage(StorageType::Float(Elem::F16)),
        ("torch", "BFloat16Storage") => Global::Storage(StorageType::Float(Elem::BF16)),
        ("torch", "DoubleStorage") => Global::Storage(StorageType::Float(Elem::F64)),
        ("torch", other) => match unsupported_storage(other) {
            Some(dtype) => Global::Storage(StorageType::Unsupported(dtype)),
            None => return Err(forbidden(module, name)),
        },
        _ => return Err(forbidden(module, name)),
    };
    Ok(g)
}

/// torch's other storage classes: inert type tags, refused later with the
/// tensor's name rather than as a forbidden import.
fn unsupported_storage(name: &str) -> Option<&'static str> {
    Some(match name {
        "LongStorage" => "int64 (torch.LongStorage)",
        "IntStorage" => "int32 (torch.IntStorage)",
        "ShortStorage" => "int16 (torch.ShortStorage)",
        "CharStorage" => "int8 (torch.CharStorage)",
        "ByteStorage" => "uint8 (torch.ByteStorage)",
        "BoolStorage" => "bool (torch.BoolStorage)",
        "ComplexHalfStorage" => "complex32 (torch.ComplexHalfStorage)",
        "ComplexFloatStorage" => "complex64 (torch.ComplexFloatStorage)",
        "ComplexDoubleStorage" => "complex128 (torch.ComplexDoubleStorage)",
        "QInt8Storage" => "qint8 (torch.QInt8Storage)",
        "QUInt8Storage" => "quint8 (torch.QUInt8Storage)",
        "QInt32Storage" => "qint32 (torch.QInt32Storage)",
        "UntypedStorage" => "untyped bytes (torch.UntypedStorage)",
        _ => return None,
    })
}

fn forbidden(module: &str, name: &str) -> CheckpointError {
    CheckpointError::ForbiddenGlobal {
        module: module.to_owned(),
        name: name.to_owned(),
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn run(pkl: &[u8]) -> Result<Value, CheckpointError> {
        Vm::new(pkl).run()
    }

    #[test]
    fn integers_of_every_width() {
        let cases: [(&[u8], i64); 6] = [
            (b"K\xff.", 255),
            (b"M\x01\x02.", 0x0201),
            (b"J\xfe\xff\xff\xff.", -2),
            (b"\x8a\x00.", 0),
            (b"\x8a\x02\x00\x80.", -32768),
            (b"\x8a\x05\x00\x00\x00\x00\x01.", 1 << 32),
        ];
        for (pkl, want) in cases {
            match run(pkl) {
                Ok(Value::Int(v)) => assert_eq!(v, want, "{pkl:?}"),
                other => panic!("{pkl:?}: {other:?}"),
            }
        }
    }

    #[test]
    fn protocol4_opcodes_frame_memoize_short_unicode() {
        // FRAME, SHORT_BINUNICODE, MEMOIZE, BINGET 0, TUPLE2, STOP.
        let pkl = b"\x80\x04\x95\x08\x00\x00\x00\x00\x00\x00\x00\x8c\x02ab\x94h\x00\x86.";
        let Ok(Value::Tuple(t)) = run(pkl) else {
            panic!("not a tuple")
        };
        assert!(matches!(&t[..], [Value::Str(a), Value::Str(b)] if &**a == "ab" && &**b == "ab"));
    }

    #[test]
    fn mark_isolates_the_stack_below() {
        // K 1, MARK, SETITEM: the item below the MARK is out of reach.
        let err = run(b"K\x01(s.").unwrap_err();
        assert!(
            matches!(err, CheckpointError::Pickle { offset: 3, .. }),
            "{err}"
        );
    }

    #[test]
    fn lengths_are_checked_before_allocating() {
        let err = run(b"\x8d\xff\xff\xff\xff\xff\xff\xff\x7f").unwrap_err();
        assert!(
            matches!(err, CheckpointError::Pickle { offset: 0, .. }),
            "{err}"
        );
        let err = run(b"X\xff\xff\xff\xffabc").unwrap_err();
        assert!(err.to_string().contains("exceeds"), "{err}");
    }

    #[test]
    fn stack_global_is_checked_like_global() {
        let err = run(b"\x8c\x02os\x8c\x06system\x93.").unwrap_err();
        assert!(
            matches!(&err, CheckpointError::ForbiddenGlobal { module, name } if module == "os" && name == "system"),
            "{err}"
        );
    }
}
