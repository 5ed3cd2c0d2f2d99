//! What tract may see: `perception.onnx` checked against an allow-list before tract parses it.
//!
//! tract allocates what a graph declares (a `ConstantOfShape` of 10^10 values, an initializer
//! that claims 2^40 of them), and an allocation failure aborts the process: no error can be
//! caught after it. So the graph is decoded here first (protobuf decoding allocates at most in
//! proportion to the file, which the model-file limit bounds) and refused, by name, unless:
//! - every node is one of the operators our exporter writes ([`OPERATORS`]), in the default
//!   domain, with only the attributes that operator takes, each a small integer (a kernel, a
//!   stride, a padding, an axis) or a finite float; no subgraphs, no functions, no sparse or
//!   external tensors;
//! - every initializer is f32 or i64, declares at most [`MAX_TENSOR_VALUES`] values, and holds
//!   exactly the values it declares;
//! - every graph input and output has a static shape of at most [`MAX_TENSOR_VALUES`] values;
//! - every node reads only values defined before it (inputs, initializers, earlier outputs).
//!
//! After it, [`check_facts`] checks every shape tract infers for the typed graph, before the
//! graph is optimised or run.

use prost::Message;
use tract_onnx::pb::{attribute_proto::AttributeType, tensor_proto::DataType, type_proto, ModelProto};
use tract_onnx::prelude::*;

use crate::limits::MAX_MODEL_FILE_BYTES;

/// The operators our exporter writes, and the attributes each takes.
pub const OPERATORS: [(&str, &[&str]); 12] = [
    ("Conv", &["kernel_shape", "pads", "strides", "dilations", "group"]),
    ("MaxPool", &["kernel_shape", "pads", "strides"]),
    ("Relu", &[]),
    ("Flatten", &["axis"]),
    ("Concat", &["axis"]),
    ("Gemm", &["transA", "transB", "alpha", "beta"]),
    ("Slice", &[]),
    ("Add", &[]),
    ("Sub", &[]),
    ("Mul", &[]),
    ("Sigmoid", &[]),
    ("Tanh", &[]),
];

/// Most values of any tensor: as many f32s as the largest model file holds.
pub const MAX_TENSOR_VALUES: u64 = MAX_MODEL_FILE_BYTES / 4;
/// Most nodes of a graph (the shipped one has 35).
pub const MAX_NODES: usize = 4096;
/// Largest integer attribute (a kernel side, a stride, a padding, an axis).
pub const MAX_INT_ATTRIBUTE: i64 = 64;

/// Why a graph was refused before tract saw it.
#[derive(Debug, thiserror::Error)]
pub enum GraphRefused {
    #[error("not a readable ONNX model: {0}")]
    Decode(prost::DecodeError),
    #[error("the model has no graph")]
    NoGraph,
    #[error("{0} nodes, above the limit of {MAX_NODES}")]
    TooManyNodes(usize),
    #[error("node `{node}`: operator `{op}` (domain `{domain}`) is not one the exporter writes")]
    Operator { node: String, op: String, domain: String },
    #[error("node `{node}` ({op}): attribute `{attribute}` {problem}")]
    Attribute { node: String, op: String, attribute: String, problem: String },
    #[error("node `{node}` reads `{input}`, which nothing before it defines")]
    Undefined { node: String, input: String },
    #[error("tensor `{tensor}`: {problem}")]
    Tensor { tensor: String, problem: String },
    #[error("the model holds {0}, which the exporter never writes")]
    Unsupported(&'static str),
}

fn tensor(name: &str, problem: impl Into<String>) -> GraphRefused {
    GraphRefused::Tensor { tensor: name.to_string(), problem: problem.into() }
}

/// The product of `dims`, each from 0 to the limit, or why not.
fn volume(name: &str, dims: impl IntoIterator<Item = i64>) -> Result<u64, GraphRefused> {
    let mut n: u64 = 1;
    for d in dims {
        let d = u64::try_from(d).map_err(|_| tensor(name, format!("a negative dimension {d}")))?;
        n = n
            .checked_mul(d)
            .filter(|&n| n <= MAX_TENSOR_VALUES)
            .ok_or_else(|| tensor(name, format!("declares more than {MAX_TENSOR_VALUES} values")))?;
    }
    Ok(n)
}

/// Checks `bytes` (a `perception.onnx`) against the allow-list of the module's documentation.
pub fn check_graph(bytes: &[u8]) -> Result<(), GraphRefused> {
    let model = ModelProto::decode(bytes).map_err(GraphRefused::Decode)?;
    if !model.functions.is_empty() {
        return Err(GraphRefused::Unsupported("functions"));
    }
    let graph = model.graph.as_ref().ok_or(GraphRefused::NoGraph)?;
    if !graph.sparse_initializer.is_empty() {
        return Err(GraphRefused::Unsupported("sparse initializers"));
    }
    if graph.node.len() > MAX_NODES {
        return Err(GraphRefused::TooManyNodes(graph.node.len()));
    }
    let mut defined = std::collections::HashSet::new();
    for value in graph.input.iter().chain(&graph.output) {
        let Some(type_proto::Value::TensorType(t)) = value.r#type.as_ref().and_then(|t| t.value.as_ref()) else {
            return Err(tensor(&value.name, "is not a tensor"));
        };
        if t.elem_type != DataType::Float as i32 {
            return Err(tensor(&value.name, "is not f32"));
        }
        let shape = t.shape.as_ref().ok_or_else(|| tensor(&value.name, "has no shape"))?;
        let mut dims = Vec::with_capacity(shape.dim.len().min(8));
        for d in &shape.dim {
            match d.value {
                Some(tract_onnx::pb::tensor_shape_proto::dimension::Value::DimValue(v)) if v > 0 => dims.push(v),
                _ => return Err(tensor(&value.name, "has a dimension that is not a fixed number above 0")),
            }
        }
        volume(&value.name, dims)?;
    }
    defined.extend(graph.input.iter().map(|v| v.name.as_str()));
    for init in &graph.initializer {
        let name = init.name.as_str();
        if init.data_location == Some(1) || !init.external_data.is_empty() {
            return Err(tensor(name, "keeps its data outside the file"));
        }
        let declared = volume(name, init.dims.iter().copied())?;
        let held = if init.data_type == DataType::Float as i32 {
            if init.raw_data.is_empty() {
                init.float_data.len() as u64
            } else {
                init.raw_data.len() as u64 / 4
            }
        } else if init.data_type == DataType::Int64 as i32 {
            if init.raw_data.is_empty() {
                init.int64_data.len() as u64
            } else {
                init.raw_data.len() as u64 / 8
            }
        } else {
            return Err(tensor(name, format!("has data type {}, not f32 or i64", init.data_type)));
        };
        if held != declared
            || (!init.raw_data.is_empty()
                && init.raw_data.len() as u64 % if init.data_type == DataType::Float as i32 { 4 } else { 8 } != 0)
        {
            return Err(tensor(name, format!("declares {declared} values and holds {held}")));
        }
        defined.insert(name);
    }
    for node in &graph.node {
        let Some((op, attributes)) = OPERATORS.iter().find(|(op, _)| *op == node.op_type) else {
            return Err(GraphRefused::Operator {
                node: node.name.clone(),
                op: node.op_type.clone(),
                domain: node.domain.clone(),
            });
        };
        if !(node.domain.is_empty() || node.domain == "ai.onnx") {
            return Err(GraphRefused::Operator {
                node: node.name.clone(),
                op: node.op_type.clone(),
                domain: node.domain.clone(),
            });
        }
        let refuse = |attribute: &str, problem: &str| GraphRefused::Attribute {
            node: node.name.clone(),
            op: op.to_string(),
            attribute: attribute.to_string(),
            problem: problem.to_string(),
        };
        for a in &node.attribute {
            if !attributes.contains(&a.name.as_str()) {
                return Err(refuse(&a.name, "is not one this operator takes here"));
            }
            let small = |v: i64| (-MAX_INT_ATTRIBUTE..=MAX_INT_ATTRIBUTE).contains(&v);
            let ok = match a.r#type {
                t if t == AttributeType::Int as i32 => small(a.i),
                t if t == AttributeType::Ints as i32 => a.ints.len() <= 8 && a.ints.iter().all(|&v| small(v)),
                t if t == AttributeType::Float as i32 => a.f.is_finite(),
                _ => false,
            };
            if !ok {
                return Err(refuse(
                    &a.name,
                    &format!("must be a finite number or integers within +-{MAX_INT_ATTRIBUTE}"),
                ));
            }
            if a.name == "group" && a.i != 1 {
                return Err(refuse(&a.name, "must be 1"));
            }
            let positive = ["kernel_shape", "strides", "dilations"].contains(&a.name.as_str());
            if positive && a.ints.iter().any(|&v| v < 1) {
                return Err(refuse(&a.name, "must be at least 1"));
            }
            if a.name == "pads" && a.ints.iter().any(|&v| v < 0) {
                return Err(refuse(&a.name, "must be at least 0"));
            }
        }
        for input in node.input.iter().filter(|i| !i.is_empty()) {
            if !defined.contains(input.as_str()) {
                return Err(GraphRefused::Undefined { node: node.name.clone(), input: input.clone() });
            }
        }
        defined.extend(node.output.iter().map(|o| o.as_str()));
    }
    for output in &graph.output {
        if !defined.contains(output.name.as_str()) {
            return Err(GraphRefused::Undefined { node: "(graph output)".into(), input: output.name.clone() });
        }
    }
    Ok(())
}

/// Checks every value tract infers for the typed `model`: a fixed shape of at most
/// [`MAX_TENSOR_VALUES`] values.
pub fn check_facts(model: &TypedModel) -> Result<(), GraphRefused> {
    for node in model.nodes() {
        for (slot, output) in node.outputs.iter().enumerate() {
            let name = if slot == 0 { node.name.clone() } else { format!("{}:{slot}", node.name) };
            let dims = output
                .fact
                .shape
                .as_concrete()
                .ok_or_else(|| tensor(&name, format!("has a shape tract cannot fix ({:?})", output.fact.shape)))?;
            volume(&name, dims.iter().map(|&d| d as i64))?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use tract_onnx::pb::{AttributeProto, NodeProto, TensorProto};

    fn shipped() -> ModelProto {
        let bytes = std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/../models/default/perception.onnx")).unwrap();
        ModelProto::decode(bytes.as_slice()).unwrap()
    }

    fn refused(model: &ModelProto) -> String {
        check_graph(&model.encode_to_vec()).unwrap_err().to_string()
    }

    #[test]
    fn the_shipped_graph_passes_and_crafted_ones_are_refused_by_name() {
        let model = shipped();
        check_graph(&model.encode_to_vec()).unwrap();

        let mut m = model.clone();
        let g = m.graph.as_mut().unwrap();
        g.node.insert(
            0,
            NodeProto {
                name: "bomb".into(),
                op_type: "ConstantOfShape".into(),
                input: vec!["view".into()],
                output: vec!["huge".into()],
                ..Default::default()
            },
        );
        assert_eq!(refused(&m), "node `bomb`: operator `ConstantOfShape` (domain ``) is not one the exporter writes");

        let mut m = model.clone();
        let init = &mut m.graph.as_mut().unwrap().initializer[0];
        let name = init.name.clone();
        init.dims = vec![1 << 20, 1 << 20];
        assert_eq!(refused(&m), format!("tensor `{name}`: declares more than {MAX_TENSOR_VALUES} values"));

        let mut m = model.clone();
        let init = &mut m.graph.as_mut().unwrap().initializer[0];
        init.dims = vec![init.dims.iter().product::<i64>() + 1];
        assert!(refused(&m).contains("declares"), "{}", refused(&m));

        let mut m = model.clone();
        m.graph.as_mut().unwrap().initializer.push(TensorProto {
            name: "strings".into(),
            data_type: DataType::String as i32,
            ..Default::default()
        });
        assert!(refused(&m).starts_with("tensor `strings`: has data type"));

        let mut m = model.clone();
        let conv = m.graph.as_mut().unwrap().node.iter_mut().find(|n| n.op_type == "Conv").unwrap();
        conv.attribute.push(AttributeProto {
            name: "strides".into(),
            r#type: AttributeType::Ints as i32,
            ints: vec![0, 0],
            ..Default::default()
        });
        assert!(refused(&m).contains("attribute `strides` must be at least 1"), "{}", refused(&m));

        let mut m = model.clone();
        let relu = m.graph.as_mut().unwrap().node.iter_mut().find(|n| n.op_type == "Relu").unwrap();
        relu.input = vec!["nowhere".into()];
        assert!(refused(&m).ends_with("reads `nowhere`, which nothing before it defines"));

        let mut m = model.clone();
        let input = &mut m.graph.as_mut().unwrap().input[0];
        if let Some(type_proto::Value::TensorType(t)) = input.r#type.as_mut().and_then(|t| t.value.as_mut()) {
            t.shape.as_mut().unwrap().dim[0].value =
                Some(tract_onnx::pb::tensor_shape_proto::dimension::Value::DimParam("batch".into()));
        }
        assert!(refused(&m).contains("has a dimension that is not a fixed number"));

        assert!(check_graph(b"\xff\xff\xff").unwrap_err().to_string().starts_with("not a readable ONNX model"));
    }
}
