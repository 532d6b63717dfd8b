//! ONNX export written from Rust with the pre-generated protobuf types of
//! `onnx-protobuf` (no protoc needed). A small graph builder plus the policy
//! graph; the detectors' LSTM graphs reuse the builder.
//!
//! Policy graph (opset 17): `obs [N,18]` (physical units, layout v1; `[N,18+h(3+k)]` for layout v1h) →
//! `Sub(mean) → Div(std)` (the trainer's observation normalization, inside
//! the graph) → `Gemm(transB=1) → Tanh → Gemm → Tanh → Gemm` → `action [N,k]`
//! (the deterministic mean action). Metadata props say what the model is.

use onnx_protobuf::tensor_proto::DataType;
use onnx_protobuf::tensor_shape_proto::{dimension, Dimension};
use onnx_protobuf::type_proto::{Tensor, Value};
use onnx_protobuf::{
    attribute_proto::AttributeType, AttributeProto, GraphProto, Message, ModelProto, NodeProto,
    OperatorSetIdProto, StringStringEntryProto, TensorProto, TensorShapeProto, TypeProto, ValueInfoProto,
};

use crate::ppo::Agent;

/// ONNX opset the graphs use.
pub const OPSET: i64 = 17;

/// Builds one ONNX graph.
#[derive(Debug, Default)]
pub struct GraphBuilder {
    graph: GraphProto,
    counter: usize,
}

fn value_info(name: &str, dims: &[Option<i64>]) -> ValueInfoProto {
    let shape = TensorShapeProto {
        dim: dims
            .iter()
            .map(|d| Dimension {
                value: Some(match d {
                    Some(v) => dimension::Value::DimValue(*v),
                    None => dimension::Value::DimParam("N".into()),
                }),
                ..Default::default()
            })
            .collect(),
        ..Default::default()
    };
    ValueInfoProto {
        name: name.into(),
        type_: Some(TypeProto {
            value: Some(Value::TensorType(Tensor {
                elem_type: DataType::FLOAT as i32,
                shape: Some(shape).into(),
                ..Default::default()
            })),
            ..Default::default()
        })
        .into(),
        ..Default::default()
    }
}

impl GraphBuilder {
    /// A graph named `name`.
    pub fn new(name: &str) -> GraphBuilder {
        GraphBuilder {
            graph: GraphProto {
                name: name.into(),
                ..Default::default()
            },
            counter: 0,
        }
    }

    /// Declare a float input; `None` dims are the dynamic batch `N`.
    pub fn input(&mut self, name: &str, dims: &[Option<i64>]) {
        self.graph.input.push(value_info(name, dims));
    }

    /// Declare a float output.
    pub fn output(&mut self, name: &str, dims: &[Option<i64>]) {
        self.graph.output.push(value_info(name, dims));
    }

    /// A float constant; returns its name.
    pub fn constant(&mut self, name: &str, dims: &[i64], data: &[f32]) -> String {
        assert_eq!(
            dims.iter().product::<i64>() as usize,
            data.len(),
            "constant {name}: dims vs data"
        );
        self.graph.initializer.push(TensorProto {
            name: name.into(),
            dims: dims.to_vec(),
            data_type: DataType::FLOAT as i32,
            float_data: data.to_vec(),
            ..Default::default()
        });
        name.into()
    }

    /// An int64 constant; returns its name.
    pub fn constant_i64(&mut self, name: &str, dims: &[i64], data: &[i64]) -> String {
        self.graph.initializer.push(TensorProto {
            name: name.into(),
            dims: dims.to_vec(),
            data_type: DataType::INT64 as i32,
            int64_data: data.to_vec(),
            ..Default::default()
        });
        name.into()
    }

    /// A node; returns the name of its (first) output. `out` names it, or one is made up.
    pub fn node(
        &mut self,
        op: &str,
        inputs: &[&str],
        out: Option<&str>,
        attrs: Vec<AttributeProto>,
    ) -> String {
        self.counter += 1;
        let output = out.map_or_else(
            || format!("{}_{}", op.to_lowercase(), self.counter),
            str::to_string,
        );
        self.graph.node.push(NodeProto {
            op_type: op.into(),
            name: format!("{op}_{}", self.counter),
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![output.clone()],
            attribute: attrs,
            ..Default::default()
        });
        output
    }

    /// Like [`GraphBuilder::node`] with several named outputs ("" for an unused optional one).
    pub fn node_multi(&mut self, op: &str, inputs: &[&str], outputs: &[&str], attrs: Vec<AttributeProto>) {
        self.counter += 1;
        self.graph.node.push(NodeProto {
            op_type: op.into(),
            name: format!("{op}_{}", self.counter),
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: outputs.iter().map(|s| s.to_string()).collect(),
            attribute: attrs,
            ..Default::default()
        });
    }

    /// The finished model with `metadata` props.
    pub fn finish(self, metadata: &[(String, String)]) -> ModelProto {
        ModelProto {
            ir_version: 8,
            opset_import: vec![OperatorSetIdProto {
                domain: String::new(),
                version: OPSET,
                ..Default::default()
            }],
            producer_name: "propguard-train".into(),
            producer_version: env!("CARGO_PKG_VERSION").into(),
            graph: Some(self.graph).into(),
            metadata_props: metadata
                .iter()
                .map(|(k, v)| StringStringEntryProto {
                    key: k.clone(),
                    value: v.clone(),
                    ..Default::default()
                })
                .collect(),
            ..Default::default()
        }
    }
}

/// An integer attribute.
pub fn attr_int(name: &str, value: i64) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        type_: AttributeType::INT.into(),
        i: value,
        ..Default::default()
    }
}

/// A float-list attribute.
pub fn attr_floats(name: &str, values: &[f32]) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        type_: AttributeType::FLOATS.into(),
        floats: values.to_vec(),
        ..Default::default()
    }
}

/// A string attribute.
pub fn attr_string(name: &str, value: &str) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        type_: AttributeType::STRING.into(),
        s: value.as_bytes().to_vec(),
        ..Default::default()
    }
}

/// The policy of `agent` as an ONNX model: input `obs [N,inputs]` (layout v1 or v1h), output `action [N,k]`.
pub fn policy_model(agent: &Agent, metadata: &[(String, String)]) -> ModelProto {
    let mut g = GraphBuilder::new("propguard_policy");
    let inputs = agent.policy.sizes[0] as i64;
    let outputs = *agent.policy.sizes.last().unwrap_or(&0) as i64;
    g.input("obs", &[None, Some(inputs)]);
    let mean: Vec<f32> = agent.norm.mean.iter().map(|&v| v as f32).collect();
    let std: Vec<f32> = agent.norm.std().iter().map(|&v| v as f32).collect();
    let mean = g.constant("obs_mean", &[inputs], &mean);
    let std = g.constant("obs_std", &[inputs], &std);
    let centred = g.node("Sub", &["obs", &mean], None, vec![]);
    let mut x = g.node("Div", &[&centred, &std], None, vec![]);
    let mlp = agent.policy.mlp();
    let layers = mlp.sizes.len() - 1;
    for l in 0..layers {
        let (w_off, b_off) = mlp.layer_offsets(l);
        let (fan_in, fan_out) = (mlp.sizes[l] as i64, mlp.sizes[l + 1] as i64);
        let w = g.constant(&format!("w{l}"), &[fan_out, fan_in], &mlp.params[w_off..b_off]);
        let b = g.constant(
            &format!("b{l}"),
            &[fan_out],
            &mlp.params[b_off..b_off + fan_out as usize],
        );
        let last = l + 1 == layers;
        let y = g.node(
            "Gemm",
            &[&x, &w, &b],
            last.then_some("action"),
            vec![attr_int("transB", 1)],
        );
        x = if last {
            y
        } else {
            g.node("Tanh", &[&y], None, vec![])
        };
    }
    g.output("action", &[None, Some(outputs)]);
    g.finish(metadata)
}

/// Serialize a model to bytes.
pub fn to_bytes(model: &ModelProto) -> anyhow::Result<Vec<u8>> {
    Ok(model.write_to_bytes()?)
}

/// `bytes` of a model with each (key, value) of `set` in its metadata
/// (replacing a key it already has); the graph is untouched.
pub fn with_metadata(bytes: &[u8], set: &[(String, String)]) -> anyhow::Result<Vec<u8>> {
    let mut model = ModelProto::parse_from_bytes(bytes)?;
    for (key, value) in set {
        match model.metadata_props.iter_mut().find(|p| &p.key == key) {
            Some(p) => p.value = value.clone(),
            None => model.metadata_props.push(StringStringEntryProto {
                key: key.clone(),
                value: value.clone(),
                ..Default::default()
            }),
        }
    }
    to_bytes(&model)
}

/// The floats of an initializer (`float_data`, or little-endian `raw_data`).
fn tensor_floats(t: &TensorProto) -> Vec<f32> {
    if t.float_data.is_empty() {
        t.raw_data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect()
    } else {
        t.float_data.clone()
    }
}

/// A policy read back from an ONNX file written by [`policy_model`]: the
/// exact weights and normalization the daemon will run.
#[derive(Debug, Clone)]
pub struct PolicyFile {
    /// Observation mean and std (the graph's Sub/Div constants).
    pub obs_mean: Vec<f32>,
    /// Observation std.
    pub obs_std: Vec<f32>,
    /// The MLP.
    pub mlp: crate::nn::Mlp,
    /// Metadata props.
    pub metadata: Vec<(String, String)>,
}

impl PolicyFile {
    /// Parse `bytes` of a policy model.
    pub fn parse(bytes: &[u8]) -> anyhow::Result<PolicyFile> {
        let model = ModelProto::parse_from_bytes(bytes)?;
        let graph = model
            .graph
            .as_ref()
            .ok_or_else(|| anyhow::anyhow!("model has no graph"))?;
        let find = |name: &str| -> anyhow::Result<&TensorProto> {
            graph
                .initializer
                .iter()
                .find(|t| t.name == name)
                .ok_or_else(|| anyhow::anyhow!("no initializer `{name}`"))
        };
        let obs_mean = tensor_floats(find("obs_mean")?);
        let obs_std = tensor_floats(find("obs_std")?);
        let mut sizes = vec![obs_mean.len()];
        let mut params = Vec::new();
        for l in 0.. {
            let Ok(w) = find(&format!("w{l}")) else { break };
            let b = find(&format!("b{l}"))?;
            anyhow::ensure!(
                w.dims.len() == 2 && w.dims[1] as usize == *sizes.last().unwrap_or(&0),
                "w{l} shape"
            );
            sizes.push(w.dims[0] as usize);
            params.extend(tensor_floats(w));
            params.extend(tensor_floats(b));
        }
        anyhow::ensure!(sizes.len() >= 2, "no layers");
        let metadata = model
            .metadata_props
            .iter()
            .map(|p| (p.key.clone(), p.value.clone()))
            .collect();
        Ok(PolicyFile {
            obs_mean,
            obs_std,
            mlp: crate::nn::Mlp { sizes, params },
            metadata,
        })
    }

    /// Read a policy model from a file.
    pub fn read(path: &std::path::Path) -> anyhow::Result<PolicyFile> {
        let bytes = std::fs::read(path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        Self::parse(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
    }

    /// What the metadata says of this policy, as the decision core reads it
    /// (the daemon's loader reads the same keys).
    pub fn info(&self, path: &std::path::Path) -> anyhow::Result<propguard_core::policy::PolicyInfo> {
        let positive = |key: &str| -> anyhow::Result<f64> {
            let v = self
                .meta(key)
                .ok_or_else(|| anyhow::anyhow!("policy metadata has no {key}"))?;
            v.parse::<f64>()
                .ok()
                .filter(|x| x.is_finite() && *x > 0.0)
                .ok_or_else(|| anyhow::anyhow!("policy metadata {key} = `{v}`: not a positive number"))
        };
        let canonical = self
            .meta("health_mask")
            .and_then(|m| m.parse::<u8>().ok())
            .and_then(propguard_core::motors::MotorHealth::from_mask)
            .ok_or_else(|| anyhow::anyhow!("policy metadata has no valid health_mask"))?;
        let action_delay_steps = match self.meta("action_delay_steps") {
            None => 0,
            Some(v) => v
                .parse()
                .map_err(|_| anyhow::anyhow!("policy metadata action_delay_steps = `{v}`"))?,
        };
        let key = propguard_core::control::AttitudeError::METADATA_KEY;
        let named = self.meta(key);
        let attitude_error = propguard_core::control::AttitudeError::from_metadata(named)
            .ok_or_else(|| anyhow::anyhow!("policy metadata {key} = `{}`", named.unwrap_or_default()))?;
        let motors = self.mlp.outputs();
        let history_steps = self.history_steps();
        let layout = propguard_core::observation::layout_id(history_steps);
        anyhow::ensure!(
            self.meta("observation_layout") == Some(layout),
            "policy metadata observation_layout = `{}`, expected {layout} for {history_steps} past steps",
            self.meta("observation_layout").unwrap_or_default()
        );
        anyhow::ensure!(
            history_steps <= propguard_core::observation::MAX_HISTORY_STEPS
                && self.obs_mean.len() == propguard_core::observation::input_len(history_steps, motors),
            "policy input has {} values, not layout {layout} with {history_steps} past steps for {motors} motors",
            self.obs_mean.len()
        );
        Ok(propguard_core::policy::PolicyInfo {
            path: path.to_path_buf(),
            motors,
            history_steps,
            canonical,
            action_scale_n: positive("action_scale_n")?,
            action_delay_steps,
            attitude_error,
            dt_s: positive("dt_s")?,
            airframe: self.meta("airframe").unwrap_or_default().to_string(),
            commit: self.meta("commit").map(str::to_string),
            shaping: propguard_core::shown_target::TargetShaping::from_metadata(|k| {
                self.meta(k).map(str::to_string)
            })?,
        })
    }

    /// The control map of this policy flying the real motor health `health`
    /// (through the symmetry onto the failure it was trained for).
    pub fn action_map(
        &self,
        airframe: &propguard_core::Airframe,
        health: propguard_core::motors::MotorHealth,
    ) -> anyhow::Result<crate::env::ActionMap> {
        Ok(self
            .info(std::path::Path::new(""))?
            .action_map(airframe, health)?)
    }

    /// Past steps of its input (its `history_steps` metadata; none = 0,
    /// layout v1; a value that is not a count is 0 here, and [`Self::info`]
    /// refuses it through the layout check).
    pub fn history_steps(&self) -> usize {
        propguard_core::observation::history_steps_from_metadata(
            self.meta(propguard_core::observation::HISTORY_STEPS_KEY),
        )
        .unwrap_or(0)
    }

    /// A metadata value.
    pub fn meta(&self, key: &str) -> Option<&str> {
        self.metadata
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_str())
    }

    /// Mean actions for raw observations `[rows][18]`, in the graph's order of operations.
    pub fn act(&self, raw_obs: &[f32]) -> Vec<f32> {
        let n = self.obs_mean.len();
        let x: Vec<f32> = raw_obs
            .iter()
            .enumerate()
            .map(|(i, v)| (v - self.obs_mean[i % n]) / self.obs_std[i % n])
            .collect();
        self.mlp.predict(&x)
    }
}

/// The metadata DESIGN.md asks of a policy model.
pub fn policy_metadata(
    agent: &Agent,
    airframe: &propguard_core::Airframe,
    health: propguard_core::motors::MotorHealth,
    training_command: &str,
    commit: &str,
) -> Vec<(String, String)> {
    let map = Some(match agent.action_scale_n {
        Some(scale) => crate::env::ActionMap::with_scale(airframe, health, scale),
        None => crate::env::ActionMap::new(airframe, health),
    });
    let failed: Vec<String> = health.failed().map(|m| m.number().to_string()).collect();
    let mut meta = vec![
        ("kind".into(), "policy".into()),
        (
            "observation_layout".into(),
            propguard_core::observation::layout_id(agent.history_steps).into(),
        ),
        ("motors".into(), health.working_count().to_string()),
        ("failed_motors".into(), failed.join(",")),
        ("health_mask".into(), health.mask().to_string()),
        ("airframe".into(), agent.airframe.clone()),
        ("dt_s".into(), "0.01".into()),
        ("allotment".into(), "cyclic: output k drives the k-th working motor in ascending PX4 order".into()),
        (
            "control".into(),
            "thrust_n = base_thrust_n + action_scale_n * action + allocate(PD torque) on working motors, clamped".into(),
        ),
        ("pd_gains".into(), format!("{:?}", crate::env::pd_gains_for(airframe, health))),
        ("training_command".into(), training_command.into()),
        ("commit".into(), commit.into()),
    ];
    if let Some(map) = map {
        meta.push(("base_thrust_n".into(), format!("{}", map.base_thrust_n)));
        meta.push(("action_scale_n".into(), format!("{}", map.action_scale_n)));
    }
    if agent.action_delay_steps > 0 {
        meta.push(("action_delay_steps".into(), agent.action_delay_steps.to_string()));
    }
    if let Some(envelope) = &agent.vehicle_envelope {
        if let Ok(json) = serde_json::to_string(envelope) {
            meta.push(("vehicle_envelope".into(), json));
        }
    }
    if agent.history_steps > 0 {
        meta.push((
            propguard_core::observation::HISTORY_STEPS_KEY.into(),
            agent.history_steps.to_string(),
        ));
    }
    // The shaping its evaluations fly by default (`eval --trim-gain` etc. change it there;
    // `propguard-train model-meta --set` records another).
    meta.extend(propguard_core::shown_target::TargetShaping::DEFAULT.to_metadata());
    if agent.attitude_error != propguard_core::control::AttitudeError::RotationVector {
        meta.push((
            propguard_core::control::AttitudeError::METADATA_KEY.into(),
            agent.attitude_error.name().into(),
        ));
    }
    meta
}

/// ONNX gate chunk `k` (i, o, f, c) is our chunk `ONNX_GATE_FROM[k]` (ours: i, f, g, o).
const ONNX_GATE_FROM: [usize; 4] = [0, 3, 1, 2];

/// Reorder the four gate chunks of `rows` (each `4H` rows of `cols`) between
/// our order and ONNX's (`to_onnx`) or back.
fn reorder_gates(data: &[f32], hidden: usize, cols: usize, to_onnx: bool) -> Vec<f32> {
    let mut out = vec![0.0; data.len()];
    let chunk = hidden * cols;
    for (k, &from) in ONNX_GATE_FROM.iter().enumerate() {
        let (dst, src) = if to_onnx { (k, from) } else { (from, k) };
        out[dst * chunk..(dst + 1) * chunk].copy_from_slice(&data[src * chunk..(src + 1) * chunk]);
    }
    out
}

/// The detector `net` over windows of `steps` ticks as an ONNX model:
/// input `window [N, T, F]` (physical units, oldest tick first) →
/// `Sub(mean) → Div(std)` → `Transpose [1,0,2]` → `LSTM` (→ `Squeeze` axis 1
/// → next `LSTM`)… → last hidden state → `Squeeze` axis 0 → `Gemm(transB=1)`
/// → `logits [N, C]` and `Softmax` → `probabilities [N, C]`.
pub fn detector_model(
    net: &crate::lstm::LstmClassifier,
    steps: usize,
    metadata: &[(String, String)],
) -> ModelProto {
    let mut g = GraphBuilder::new("propguard_detector");
    let f = net.shape.inputs as i64;
    let classes = net.shape.classes as i64;
    g.input("window", &[None, Some(steps as i64), Some(f)]);
    let mean = g.constant("input_mean", &[f], &net.input_mean);
    let std = g.constant("input_std", &[f], &net.input_std);
    let centred = g.node("Sub", &["window", &mean], None, vec![]);
    let scaled = g.node("Div", &[&centred, &std], None, vec![]);
    let mut x = g.node("Transpose", &[&scaled], None, vec![attr_ints("perm", &[1, 0, 2])]);
    let axes1 = g.constant_i64("axes_1", &[1], &[1]);
    let axes0 = g.constant_i64("axes_0", &[1], &[0]);
    let layers = net.shape.hidden.len();
    let mut last_h = String::new();
    for l in 0..layers {
        let p = net.layer(l);
        let (h, i) = (p.hidden, p.input);
        let w = reorder_gates(&net.params[p.w..p.r], h, i, true);
        let r = reorder_gates(&net.params[p.r..p.b], h, h, true);
        let mut b = reorder_gates(&net.params[p.b..p.b + 4 * h], h, 1, true);
        b.extend(std::iter::repeat_n(0.0, 4 * h));
        let w = g.constant(&format!("lstm{l}_w"), &[1, 4 * h as i64, i as i64], &w);
        let r = g.constant(&format!("lstm{l}_r"), &[1, 4 * h as i64, h as i64], &r);
        let b = g.constant(&format!("lstm{l}_b"), &[1, 8 * h as i64], &b);
        let y = format!("lstm{l}_y");
        let yh = format!("lstm{l}_yh");
        let last = l + 1 == layers;
        let outputs: [&str; 2] = [if last { "" } else { &y }, &yh];
        g.node_multi(
            "LSTM",
            &[&x, &w, &r, &b],
            &outputs,
            vec![attr_int("hidden_size", h as i64)],
        );
        if !last {
            x = g.node("Squeeze", &[&y, &axes1], None, vec![]);
        }
        last_h = yh;
    }
    let hidden = g.node("Squeeze", &[&last_h, &axes0], None, vec![]);
    let (wh, bh) = net.head();
    let top = net.shape.top() as i64;
    let w = g.constant("head_w", &[classes, top], &net.params[wh..bh]);
    let b = g.constant("head_b", &[classes], &net.params[bh..bh + classes as usize]);
    let logits = g.node(
        "Gemm",
        &[&hidden, &w, &b],
        Some("logits"),
        vec![attr_int("transB", 1)],
    );
    g.node(
        "Softmax",
        &[&logits],
        Some("probabilities"),
        vec![attr_int("axis", 1)],
    );
    g.output("logits", &[None, Some(classes)]);
    g.output("probabilities", &[None, Some(classes)]);
    g.finish(metadata)
}

/// An integer-list attribute.
pub fn attr_ints(name: &str, values: &[i64]) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        type_: AttributeType::INTS.into(),
        ints: values.to_vec(),
        ..Default::default()
    }
}

/// A detector read back from an ONNX file written by [`detector_model`].
#[derive(Debug, Clone)]
pub struct DetectorFile {
    /// The network with its normalization.
    pub net: crate::lstm::LstmClassifier,
    /// Window length (ticks).
    pub steps: usize,
    /// Metadata props.
    pub metadata: Vec<(String, String)>,
}

impl DetectorFile {
    /// Parse `bytes` of a detector model.
    pub fn parse(bytes: &[u8]) -> anyhow::Result<DetectorFile> {
        let model = ModelProto::parse_from_bytes(bytes)?;
        let graph = model
            .graph
            .as_ref()
            .ok_or_else(|| anyhow::anyhow!("model has no graph"))?;
        let find = |name: &str| -> anyhow::Result<Vec<f32>> {
            let t = graph
                .initializer
                .iter()
                .find(|t| t.name == name)
                .ok_or_else(|| anyhow::anyhow!("no initializer `{name}`"))?;
            Ok(tensor_floats(t))
        };
        let metadata: Vec<(String, String)> = model
            .metadata_props
            .iter()
            .map(|p| (p.key.clone(), p.value.clone()))
            .collect();
        let meta = |k: &str| {
            metadata
                .iter()
                .find(|(key, _)| key == k)
                .map(|(_, v)| v.clone())
                .ok_or_else(|| anyhow::anyhow!("detector metadata has no `{k}`"))
        };
        anyhow::ensure!(
            meta("kind")? == "detector",
            "not a detector model (kind ≠ detector)"
        );
        let steps: usize = meta("window_steps")?
            .parse()
            .map_err(|_| anyhow::anyhow!("window_steps is not a number"))?;
        let input_mean = find("input_mean")?;
        let input_std = find("input_std")?;
        let mut hidden = Vec::new();
        let mut layers = Vec::new();
        for l in 0.. {
            let Ok(w) = find(&format!("lstm{l}_w")) else { break };
            let r = find(&format!("lstm{l}_r"))?;
            let b = find(&format!("lstm{l}_b"))?;
            let h = b.len() / 8;
            anyhow::ensure!(h > 0 && r.len() == 4 * h * h, "lstm{l} shapes");
            let i = w.len() / (4 * h);
            layers.push((w, r, b, h, i));
            hidden.push(h);
        }
        anyhow::ensure!(!hidden.is_empty(), "no LSTM layers");
        let head_w = find("head_w")?;
        let head_b = find("head_b")?;
        let shape = crate::lstm::LstmShape {
            inputs: input_mean.len(),
            hidden,
            classes: head_b.len(),
        };
        let mut params = Vec::with_capacity(shape.param_count());
        for (l, (w, r, b, h, i)) in layers.into_iter().enumerate() {
            anyhow::ensure!(i == shape.layer_input_width(l), "lstm{l}: input width {i}");
            anyhow::ensure!(
                b[4 * h..].iter().all(|&v| v == 0.0),
                "lstm{l}: recurrent bias not zero"
            );
            params.extend(reorder_gates(&w, h, i, false));
            params.extend(reorder_gates(&r, h, h, false));
            params.extend(reorder_gates(&b[..4 * h], h, 1, false));
        }
        params.extend(head_w);
        params.extend(head_b);
        anyhow::ensure!(params.len() == shape.param_count(), "parameter count");
        Ok(DetectorFile {
            net: crate::lstm::LstmClassifier {
                shape,
                params,
                input_mean,
                input_std,
            },
            steps,
            metadata,
        })
    }

    /// Read a detector model from a file.
    pub fn read(path: &std::path::Path) -> anyhow::Result<DetectorFile> {
        let bytes = std::fs::read(path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        Self::parse(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
    }

    /// A metadata value.
    pub fn meta(&self, key: &str) -> Option<&str> {
        self.metadata
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_str())
    }
}
