//! The perception step as an ONNX graph, written with the prost types that tract-onnx ships.
//!
//! Plain ops only (Conv, Relu, MaxPool, Flatten, Gemm, Concat, Slice, Add, Sub, Mul, Sigmoid,
//! Tanh), so tract, candle-onnx and other runtimes all run it; the GRU cell is spelled out
//! (candle-onnx has no `GRU` op). BatchNorm is folded into the convolutions:
//! `W' = W * s`, `b' = (b - mean) * s + beta` with `s = gamma / sqrt(var + eps)` per channel.
//! Initializers keep the checkpoint's tensor names (`encoder.0.conv.weight` holds the folded
//! kernel). A residual block (the trainer's `model.form = "residual"`) is
//! `Conv -> Relu -> Conv2 -> Add(the first Conv) -> Relu -> MaxPool`, its second convolution's
//! batch norm folded into `encoder.{i}.conv2.*`.

use candle_core::{DType, Tensor};
use metaview_runtime::model_folder::{INPUT_PREVIOUS_MOVE, INPUT_STATE, INPUT_VIEW, OUTPUT_POLICY, OUTPUT_STATE};
use metaview_trainer::network::{BatchNorm2d, MetaViewNet};
use tract_onnx::pb::{
    attribute_proto::AttributeType, tensor_proto::DataType, tensor_shape_proto, type_proto, AttributeProto, GraphProto,
    ModelProto, NodeProto, OperatorSetIdProto, TensorProto, TensorShapeProto, TypeProto, ValueInfoProto,
};

/// The pinned ONNX opset and IR version.
pub const OPSET: i64 = 13;
pub const IR_VERSION: i64 = 7;

struct GraphBuilder {
    graph: GraphProto,
}

fn values(t: &Tensor) -> candle_core::Result<Vec<f32>> {
    t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()
}

fn value_info(name: &str, dims: &[usize]) -> ValueInfoProto {
    let dim = dims
        .iter()
        .map(|&d| tensor_shape_proto::Dimension {
            value: Some(tensor_shape_proto::dimension::Value::DimValue(d as i64)),
            ..Default::default()
        })
        .collect();
    ValueInfoProto {
        name: name.into(),
        r#type: Some(TypeProto {
            value: Some(type_proto::Value::TensorType(type_proto::Tensor {
                elem_type: DataType::Float as i32,
                shape: Some(TensorShapeProto { dim }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

fn ints(name: &str, values: &[i64]) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Ints as i32,
        ints: values.to_vec(),
        ..Default::default()
    }
}

fn int(name: &str, value: i64) -> AttributeProto {
    AttributeProto { name: name.into(), r#type: AttributeType::Int as i32, i: value, ..Default::default() }
}

impl GraphBuilder {
    fn initializer(&mut self, name: &str, dims: &[usize], data: Vec<f32>) -> String {
        assert_eq!(dims.iter().product::<usize>(), data.len(), "{name}: shape and data agree");
        self.graph.initializer.push(TensorProto {
            name: name.into(),
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type: DataType::Float as i32,
            float_data: data,
            ..Default::default()
        });
        name.into()
    }

    fn int_initializer(&mut self, name: &str, data: Vec<i64>) -> String {
        self.graph.initializer.push(TensorProto {
            name: name.into(),
            dims: vec![data.len() as i64],
            data_type: DataType::Int64 as i32,
            int64_data: data,
            ..Default::default()
        });
        name.into()
    }

    /// Adds a node whose single output is named `output` (the node takes the same name).
    fn node(&mut self, op: &str, inputs: &[&str], output: &str, attributes: Vec<AttributeProto>) -> String {
        self.graph.node.push(NodeProto {
            name: output.into(),
            op_type: op.into(),
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![output.into()],
            attribute: attributes,
            ..Default::default()
        });
        output.into()
    }

    fn linear(&mut self, input: &str, layer: &candle_nn::Linear, name: &str) -> candle_core::Result<String> {
        let w = layer.weight();
        let (out, inp) = w.dims2()?;
        let b = layer.bias().expect("every linear layer has a bias");
        let w = self.initializer(&format!("{name}.weight"), &[out, inp], values(w)?);
        let b = self.initializer(&format!("{name}.bias"), &[out], values(b)?);
        Ok(self.node("Gemm", &[input, &w, &b], name, vec![int("transB", 1)]))
    }

    /// A 3x3 convolution (pad 1) with `bn` (running statistics) folded into its weight and
    /// bias, the initializers `{name}.weight` and `{name}.bias`, the node `name`.
    fn folded_conv(
        &mut self,
        input: &str,
        conv: &candle_nn::Conv2d,
        bn: &BatchNorm2d,
        name: &str,
    ) -> candle_core::Result<String> {
        let scale = (bn.running_var.as_detached_tensor() + bn.eps)?.sqrt()?.recip()?.mul(&bn.weight)?;
        let shift = (&bn.bias - (bn.running_mean.as_detached_tensor() * &scale)?)?;
        let w = conv.weight();
        let (out, inp, kh, kw) = w.dims4()?;
        let folded_w = w.broadcast_mul(&scale.reshape((out, 1, 1, 1))?)?;
        let conv_bias = conv.bias().expect("encoder convolutions have a bias");
        let folded_b = ((conv_bias * &scale)? + shift)?;
        let w = self.initializer(&format!("{name}.weight"), &[out, inp, kh, kw], values(&folded_w)?);
        let b = self.initializer(&format!("{name}.bias"), &[out], values(&folded_b)?);
        Ok(self.node(
            "Conv",
            &[input, &w, &b],
            name,
            vec![ints("kernel_shape", &[3, 3]), ints("pads", &[1, 1, 1, 1]), ints("strides", &[1, 1])],
        ))
    }

    /// Columns `[start, start + len)` of a `[1, C]` value.
    fn columns(&mut self, input: &str, start: usize, len: usize, name: &str) -> String {
        let s = self.int_initializer(&format!("{name}.starts"), vec![start as i64]);
        let e = self.int_initializer(&format!("{name}.ends"), vec![(start + len) as i64]);
        let a = self.int_initializer(&format!("{name}.axes"), vec![1]);
        self.node("Slice", &[input, &s, &e, &a], name, vec![])
    }
}

/// The one-glimpse graph of `net` (deployment mode: BatchNorm running statistics, folded).
pub fn perception_graph(net: &MetaViewNet, producer_version: &str) -> candle_core::Result<ModelProto> {
    let s = net.image_size;
    let (m, h) = (net.moves.len(), net.config.hidden);
    let mut g = GraphBuilder { graph: GraphProto { name: "metaview_perception".into(), ..Default::default() } };
    g.graph.input = vec![
        value_info(INPUT_VIEW, &[1, 1, s, s]),
        value_info(INPUT_PREVIOUS_MOVE, &[1, m]),
        value_info(INPUT_STATE, &[1, h]),
    ];
    g.graph.output = vec![value_info(OUTPUT_STATE, &[1, h]), value_info(OUTPUT_POLICY, &[1, m])];

    let mut x = INPUT_VIEW.to_string();
    for (i, block) in net.encoder.iter().enumerate() {
        let name = format!("encoder.{i}");
        let mut conv = g.folded_conv(&x, &block.conv, &block.bn, &format!("{name}.conv"))?;
        if let Some(second) = &block.second {
            let rectified = g.node("Relu", &[&conv], &format!("{name}.conv.relu"), vec![]);
            let conv2 = g.folded_conv(&rectified, &second.conv, &second.bn, &format!("{name}.conv2"))?;
            conv = g.node("Add", &[&conv, &conv2], &format!("{name}.skip"), vec![]);
        }
        let relu = g.node("Relu", &[&conv], &format!("{name}.relu"), vec![]);
        x = g.node(
            "MaxPool",
            &[&relu],
            &format!("{name}.pool"),
            vec![ints("kernel_shape", &[2, 2]), ints("strides", &[2, 2])],
        );
    }
    let features = g.node("Flatten", &[&x], "features", vec![int("axis", 1)]);
    let moved = g.linear(INPUT_PREVIOUS_MOVE, &net.move_embedding, "move_embedding")?;
    let joined = g.node("Concat", &[&features, &moved], "fusion.input", vec![int("axis", 1)]);
    let fusion = g.linear(&joined, &net.fusion, "fusion")?;
    let fused = g.node("Relu", &[&fusion], "fusion.relu", vec![]);
    let gi = g.linear(&fused, &net.gru.input, "gru.input")?;
    let gh = g.linear(INPUT_STATE, &net.gru.hidden, "gru.hidden")?;
    let gate = |gate: &str, k: usize, g: &mut GraphBuilder| {
        (
            g.columns(&gi, k * h, h, &format!("gru.input.{gate}")),
            g.columns(&gh, k * h, h, &format!("gru.hidden.{gate}")),
        )
    };
    let (ir, hr) = gate("r", 0, &mut g);
    let (iz, hz) = gate("z", 1, &mut g);
    let (inn, hn) = gate("n", 2, &mut g);
    let r_sum = g.node("Add", &[&ir, &hr], "gru.r.sum", vec![]);
    let r = g.node("Sigmoid", &[&r_sum], "gru.r", vec![]);
    let z_sum = g.node("Add", &[&iz, &hz], "gru.z.sum", vec![]);
    let z = g.node("Sigmoid", &[&z_sum], "gru.z", vec![]);
    let rh = g.node("Mul", &[&r, &hn], "gru.n.reset", vec![]);
    let n_sum = g.node("Add", &[&inn, &rh], "gru.n.sum", vec![]);
    let n = g.node("Tanh", &[&n_sum], "gru.n", vec![]);
    // h' = n + z * (h - n), as the trainer's cell.
    let diff = g.node("Sub", &[INPUT_STATE, &n], "gru.state_minus_n", vec![]);
    let kept = g.node("Mul", &[&z, &diff], "gru.kept", vec![]);
    g.node("Add", &[&n, &kept], OUTPUT_STATE, vec![]);
    let w = g.initializer("policy.weight", &[m, h], values(net.policy.weight())?);
    let b = g.initializer("policy.bias", &[m], values(net.policy.bias().expect("policy has a bias"))?);
    g.node("Gemm", &[OUTPUT_STATE, &w, &b], OUTPUT_POLICY, vec![int("transB", 1)]);
    Ok(ModelProto {
        ir_version: IR_VERSION,
        opset_import: vec![OperatorSetIdProto { domain: String::new(), version: OPSET }],
        producer_name: "metaview-export".into(),
        producer_version: producer_version.into(),
        graph: Some(g.graph),
        ..Default::default()
    })
}
