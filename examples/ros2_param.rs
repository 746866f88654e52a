//! A small `ros2 param` for a running node, through its rcl_interfaces services (ros2-client's Enhanced service
//! mapping, the Fast DDS request format). Prints one JSON object with the reply.
//!
//!     ros2_param set /endfuser num_candidates 64 [name value ...]   # one SetParameters request
//!     ros2_param set-atomically /endfuser name value [name value ...]
//!     ros2_param get /endfuser name [name ...]
//!     ros2_param describe /endfuser name [name ...]
//!     ros2_param list /endfuser
//!
//! Values are YAML, as `ros2 param set` reads them: `64` is an integer, `64.0` a double, `'64'` a string, `.nan`
//! and `.inf` doubles; `!notset` sends PARAMETER_NOT_SET. Honours ROS_DOMAIN_ID and ROS_AUTOMATIC_DISCOVERY_RANGE
//! like the node. Exit code 0 only when every set was accepted.
use anyhow::{anyhow, bail, Result};
use ros2_client::parameters::raw;
use ros2_client::rcl_interfaces::*;
use ros2_client::{dds::ServiceMapping, Message, Name, NodeName, NodeOptions, Parameter, ParameterValue, QosProfile, ServiceTypeName};
use serde_json::json;
use std::time::Duration;

/// How long to wait for the node's service to be discovered: each call is a fresh DDS participant.
const DISCOVERY_WAIT: Duration = Duration::from_secs(30);

fn value(s: &str) -> Result<ParameterValue> {
    if s == "!notset" {
        return Ok(ParameterValue::NotSet);
    }
    match endfuser::ros::params::to_ros_value(&serde_yaml::from_str(s)?) {
        ParameterValue::NotSet => bail!("cannot send `{s}`"),
        v => Ok(v),
    }
}

fn pairs(rest: &[String]) -> Result<Vec<raw::Parameter>> {
    if rest.is_empty() || rest.len() % 2 != 0 {
        bail!("expected name value [name value ...]");
    }
    rest.chunks(2).map(|c| Ok(Parameter { name: c[0].clone(), value: value(&c[1])? }.into())).collect()
}

async fn call<Req: Message + Clone + 'static, Resp: Message + 'static>(me: &mut ros2_client::dds::Node, node: &str, service: &str, ty: &str, req: Req) -> Result<Resp> {
    let qos = QosProfile::publisher_default();
    let client = me.create_client::<Req, Resp>(ServiceMapping::Enhanced, &Name::new(node, service).map_err(|e| anyhow!("{e:?}"))?, &ServiceTypeName::new("rcl_interfaces", ty), qos.clone(), qos)?;
    tokio::time::timeout(DISCOVERY_WAIT, client.wait_for_service(me)).await.map_err(|_| anyhow!("no {service} service on {node} after {} s", DISCOVERY_WAIT.as_secs()))?;
    let id = client.async_send_request(req).await.map_err(|e| anyhow!("{e:?}"))?;
    tokio::time::timeout(Duration::from_secs(10), client.async_receive_response(id)).await?.map_err(|e| anyhow!("{e:?}"))
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [verb, node, rest @ ..] = args.as_slice() else {
        bail!("usage: ros2_param set|set-atomically|get|describe|list <node> [...]");
    };
    let ctx = endfuser::ros::node::ros_context()?;
    let mut me = ctx.new_node(NodeName::new("/", "endfuser_ros2_param").unwrap(), NodeOptions::new()).map_err(|e| anyhow!("{e:?}"))?;
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
    rt.block_on(async move {
        tokio::spawn(me.spinner().map_err(|e| anyhow!("{e:?}"))?.spin());
        let names = rest.to_vec();
        let (out, ok) = match verb.as_str() {
            "set" => {
                let r: SetParametersResponse = call(&mut me, node, "set_parameters", "SetParameters", SetParametersRequest { parameter: pairs(rest)? }).await?;
                let ok = r.results.iter().all(|x| x.successful);
                (json!({"results": r.results.iter().map(|x| json!({"successful": x.successful, "reason": x.reason})).collect::<Vec<_>>()}), ok)
            }
            "set-atomically" => {
                let r: SetParametersAtomicallyResponse = call(&mut me, node, "set_parameters_atomically", "SetParametersAtomically", SetParametersRequest { parameter: pairs(rest)? }).await?;
                (json!({"successful": r.result.successful, "reason": r.result.reason}), r.result.successful)
            }
            "get" => {
                let r: GetParametersResponse = call(&mut me, node, "get_parameters", "GetParameters", GetParametersRequest { names }).await?;
                let v: Vec<_> = r.values.into_iter().map(|v| format!("{:?}", ParameterValue::from(v))).collect();
                (json!({"values": v}), true)
            }
            "describe" => {
                let r: DescribeParametersResponse = call(&mut me, node, "describe_parameters", "DescribeParameters", DescribeParametersRequest { names }).await?;
                let d: Vec<_> = r
                    .values
                    .iter()
                    .map(|d| {
                        json!({"name": d.name, "type": d.r#type, "read_only": d.read_only, "description": d.description, "additional_constraints": d.additional_constraints,
                               "integer_range": d.integer_range.iter().map(|r| [r.from_value, r.to_value]).collect::<Vec<_>>(),
                               "floating_point_range": d.floating_point_range.iter().map(|r| [r.from_value, r.to_value]).collect::<Vec<_>>()})
                    })
                    .collect();
                (json!({"descriptors": d}), true)
            }
            "list" => {
                let r: ListParametersResponse = call(&mut me, node, "list_parameters", "ListParameters", ListParametersRequest { prefixes: vec![], depth: 0 }).await?;
                (json!({"names": r.result.names, "prefixes": r.result.prefixes}), true)
            }
            other => bail!("unknown verb `{other}`"),
        };
        println!("{out}");
        if ok {
            Ok(())
        } else {
            bail!("refused")
        }
    })
}
