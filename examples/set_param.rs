//! Set one parameter of a running node through its rcl_interfaces/SetParameters service, the way `ros2 param set`
//! does (ros2-client's Enhanced service mapping, i.e. the Fast DDS request format).
//!
//!     set_param /endfuser safety_lambda 0.25
//!
//! Honours ROS_DOMAIN_ID and ROS_AUTOMATIC_DISCOVERY_RANGE like the node. Exit code 0 only when the node accepted.
use ros2_client::rcl_interfaces::{SetParametersRequest, SetParametersResponse};
use ros2_client::{dds::ServiceMapping, Name, NodeName, NodeOptions, Parameter, ParameterValue, QosProfile, ServiceTypeName};
use std::time::Duration;

/// How long to wait for the node's service to be discovered. Each call is a fresh DDS participant; it usually
/// matches within seconds, but once, during the full test suite, 10 s was not enough.
const DISCOVERY_WAIT: Duration = Duration::from_secs(30);

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [node, name, value] = args.as_slice() else {
        anyhow::bail!("usage: set_param <node> <name> <value>");
    };
    let value = match serde_yaml::from_str::<serde_yaml::Value>(value)? {
        serde_yaml::Value::Bool(b) => ParameterValue::Boolean(b),
        serde_yaml::Value::Number(n) if n.is_i64() => ParameterValue::Integer(n.as_i64().unwrap()),
        serde_yaml::Value::Number(n) => ParameterValue::Double(n.as_f64().unwrap()),
        _ => ParameterValue::String(value.clone()),
    };
    let ctx = endfuser::ros::node::ros_context()?;
    let mut me = ctx.new_node(NodeName::new("/", "endfuser_set_param").unwrap(), NodeOptions::new()).map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let qos = QosProfile::publisher_default();
    let client = me.create_client::<SetParametersRequest, SetParametersResponse>(
        ServiceMapping::Enhanced,
        &Name::new(node, "set_parameters").map_err(|e| anyhow::anyhow!("{e:?}"))?,
        &ServiceTypeName::new("rcl_interfaces", "SetParameters"),
        qos.clone(),
        qos,
    )?;
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
    rt.block_on(async move {
        tokio::spawn(me.spinner().map_err(|e| anyhow::anyhow!("{e:?}"))?.spin());
        tokio::time::timeout(DISCOVERY_WAIT, client.wait_for_service(&me)).await.map_err(|_| anyhow::anyhow!("no set_parameters service on {node} after {} s", DISCOVERY_WAIT.as_secs()))?;
        let req = SetParametersRequest { parameter: vec![Parameter { name: name.clone(), value }.into()] };
        let id = client.async_send_request(req).await.map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let resp = tokio::time::timeout(Duration::from_secs(10), client.async_receive_response(id)).await?.map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let r = &resp.results[0];
        println!("successful={} reason={}", r.successful, r.reason);
        if r.successful { Ok(()) } else { anyhow::bail!("rejected: {}", r.reason) }
    })
}
