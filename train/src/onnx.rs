//! ONNX export written from Rust with the pre-generated protobuf types of
//! `onnx-protobuf` (no protoc needed). A small graph builder plus the policy
//! graph; the detectors' LSTM graphs reuse the builder.
//!
//! Policy graph (opset 17): `obs [N,18]` (physical units, layout v1) →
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

/// The policy of `agent` as an ONNX model: input `obs [N,18]`, output `action [N,k]`.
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
        let floats = |t: &TensorProto| -> Vec<f32> {
            if t.float_data.is_empty() {
                t.raw_data
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect()
            } else {
                t.float_data.clone()
            }
        };
        let obs_mean = floats(find("obs_mean")?);
        let obs_std = floats(find("obs_std")?);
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
            params.extend(floats(w));
            params.extend(floats(b));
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

    /// The control map of this policy flying the real motor health `health`
    /// (through the symmetry onto the failure it was trained for).
    pub fn action_map(
        &self,
        airframe: &propguard_core::Airframe,
        health: propguard_core::motors::MotorHealth,
    ) -> anyhow::Result<crate::env::ActionMap> {
        let scale: f64 = self
            .meta("action_scale_n")
            .ok_or_else(|| anyhow::anyhow!("policy metadata has no action_scale_n"))?
            .parse()
            .map_err(|_| anyhow::anyhow!("policy metadata action_scale_n is not a number"))?;
        anyhow::ensure!(
            scale.is_finite() && scale > 0.0,
            "policy metadata action_scale_n = {scale}"
        );
        let canonical = self
            .meta("health_mask")
            .and_then(|m| m.parse::<u8>().ok())
            .and_then(propguard_core::motors::MotorHealth::from_mask)
            .ok_or_else(|| anyhow::anyhow!("policy metadata has no valid health_mask"))?;
        let mut map = crate::env::ActionMap::for_case(airframe, health, canonical, scale)?;
        map.action_delay_steps = match self.meta("action_delay_steps") {
            None => 0,
            Some(v) => v
                .parse()
                .map_err(|_| anyhow::anyhow!("policy metadata action_delay_steps = `{v}`"))?,
        };
        Ok(map)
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
    health: propguard_core::motors::MotorHealth,
    training_command: &str,
    commit: &str,
) -> Vec<(String, String)> {
    let airframe = propguard_core::Airframe::resolve(&agent.airframe).ok();
    let map = airframe.as_ref().map(|a| match agent.action_scale_n {
        Some(scale) => crate::env::ActionMap::with_scale(a, health, scale),
        None => crate::env::ActionMap::new(a, health),
    });
    let failed: Vec<String> = health.failed().map(|m| m.number().to_string()).collect();
    let mut meta = vec![
        ("kind".into(), "policy".into()),
        ("observation_layout".into(), propguard_core::observation::LAYOUT_V1_ID.into()),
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
        ("pd_gains".into(), format!("{:?}", crate::env::pd_gains_for(health))),
        ("training_command".into(), training_command.into()),
        ("commit".into(), commit.into()),
    ];
    if let Some(map) = map {
        meta.push(("base_thrust_n".into(), format!("{}", map.base_thrust_n)));
        meta.push(("action_scale_n".into(), format!("{}", map.action_scale_n)));
    }
    meta
}
