//! The node's rcl_interfaces parameter services (list, get, get_types, set, set_atomically, describe), served from
//! [`NodeParams`] and the contracts in [`super::params::SPECS`]. ros2-client's own services would accept any value
//! the validator passes one by one and describe every parameter as writable with no range, so the node serves
//! them itself: every set is checked against its contract, a request is applied all or nothing, refusals are
//! counted, and `describe_parameters` reports ranges and `read_only`.
use super::params::{spec, NodeParams, SPECS};
use ros2_client::parameters::raw;
use ros2_client::rcl_interfaces::*;
use ros2_client::{Parameter, ParameterValue};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

type OnChange = Box<dyn Fn(&NodeParams, &[(String, ParameterValue)]) + Send + Sync>;

pub struct ParamServer {
    current: Mutex<NodeParams>,
    lock_safety: bool,
    /// Whether `reload` parameters may change now: the node is not active (the lifecycle sets it).
    pub reload_allowed: std::sync::atomic::AtomicBool,
    on_change: OnChange,
    pub refused: AtomicU64,
    pub accepted: AtomicU64,
}

impl ParamServer {
    /// `on_change` runs after each accepted request with the new parameters and the changes.
    pub fn new(params: NodeParams, on_change: OnChange) -> Self {
        let lock_safety = params.lock_safety_parameters;
        Self { current: Mutex::new(params), lock_safety, reload_allowed: std::sync::atomic::AtomicBool::new(false), on_change, refused: AtomicU64::new(0), accepted: AtomicU64::new(0) }
    }

    pub fn current(&self) -> NodeParams {
        self.current.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// Apply every change or none. On refusal the reason names the offending parameter.
    pub fn set_all(&self, changes: &[(String, ParameterValue)]) -> Result<(), (usize, String)> {
        let mut cur = self.current.lock().unwrap_or_else(|e| e.into_inner());
        match cur.with_changes(changes, self.lock_safety, self.reload_allowed.load(Ordering::Relaxed)) {
            Ok(next) => {
                *cur = next;
                self.accepted.fetch_add(1, Ordering::Relaxed);
                (self.on_change)(&cur, changes);
                Ok(())
            }
            Err(e) => {
                self.refused.fetch_add(1, Ordering::Relaxed);
                log::warn!("parameter set refused: {}", e.1);
                Err(e)
            }
        }
    }

    /// SetParameters: one result per parameter, but still all or nothing. The refused one carries its reason,
    /// the others say they were not applied because of it.
    pub fn set_parameters(&self, req: SetParametersRequest) -> SetParametersResponse {
        let changes: Vec<(String, ParameterValue)> = req.parameter.into_iter().map(Parameter::from).map(|p| (p.name, p.value)).collect();
        let results = match self.set_all(&changes) {
            Ok(()) => changes.iter().map(|_| raw::SetParametersResult { successful: true, reason: String::new() }).collect(),
            Err((bad, why)) => changes
                .iter()
                .enumerate()
                .map(|(i, _)| raw::SetParametersResult {
                    successful: false,
                    reason: if i == bad { why.clone() } else { format!("not applied: `{}` in the same request was refused", changes[bad].0) },
                })
                .collect(),
        };
        SetParametersResponse { results }
    }

    pub fn set_parameters_atomically(&self, req: SetParametersRequest) -> SetParametersAtomicallyResponse {
        let changes: Vec<(String, ParameterValue)> = req.parameter.into_iter().map(Parameter::from).map(|p| (p.name, p.value)).collect();
        let result = match self.set_all(&changes) {
            Ok(()) => raw::SetParametersResult { successful: true, reason: String::new() },
            Err((_, why)) => raw::SetParametersResult { successful: false, reason: why },
        };
        SetParametersAtomicallyResponse { result }
    }

    pub fn get_parameters(&self, req: &GetParametersRequest) -> GetParametersResponse {
        let values = self.current().values();
        GetParametersResponse { values: req.names.iter().map(|n| values.get(n).cloned().unwrap_or(ParameterValue::NotSet).into()).collect() }
    }

    pub fn get_parameter_types(&self, req: &GetParameterTypesRequest) -> GetParameterTypesResponse {
        GetParameterTypesResponse { values: req.names.iter().map(|n| spec(n).map(|s| s.descriptor(self.lock_safety, self.reload_allowed.load(Ordering::Relaxed)).r#type).unwrap_or(raw::ParameterType::NOT_SET)).collect() }
    }

    /// rclcpp's rules: a name matches a prefix when it equals it or continues it after a `.`; `depth` 0 is
    /// unlimited, else the name may have at most depth − 1 further `.`s.
    pub fn list_parameters(&self, req: &ListParametersRequest) -> ListParametersResponse {
        let deep_enough = |rest: &str| req.depth == 0 || (rest.matches('.').count() as u64) < req.depth;
        let mut names = vec![];
        let mut prefixes: Vec<String> = vec![];
        for s in SPECS {
            let n = s.name;
            let ok = if req.prefixes.is_empty() {
                deep_enough(n)
            } else {
                req.prefixes.iter().any(|p| n == p || n.strip_prefix(p.as_str()).and_then(|r| r.strip_prefix('.')).is_some_and(deep_enough))
            };
            if ok {
                names.push(n.to_string());
                if let Some((pre, _)) = n.rsplit_once('.') {
                    if !prefixes.iter().any(|p| p == pre) {
                        prefixes.push(pre.to_string());
                    }
                }
            }
        }
        ListParametersResponse { result: ListParametersResult { names, prefixes } }
    }

    pub fn describe_parameters(&self, req: &DescribeParametersRequest) -> DescribeParametersResponse {
        let unknown = |n: &str| raw::ParameterDescriptor {
            name: n.into(),
            r#type: raw::ParameterType::NOT_SET,
            description: "not declared".into(),
            additional_constraints: String::new(),
            read_only: true,
            dynamic_typing: false,
            floating_point_range: vec![],
            integer_range: vec![],
        };
        DescribeParametersResponse { values: req.names.iter().map(|n| spec(n).map(|s| s.descriptor(self.lock_safety, self.reload_allowed.load(Ordering::Relaxed))).unwrap_or_else(|| unknown(n))).collect() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    fn raw_param(name: &str, value: ParameterValue) -> raw::Parameter {
        Parameter { name: name.into(), value }.into()
    }

    fn server(lock: bool) -> (ParamServer, Arc<Mutex<Vec<String>>>) {
        let seen = Arc::new(Mutex::new(vec![]));
        let s2 = seen.clone();
        let p = NodeParams { lock_safety_parameters: lock, ..Default::default() };
        (ParamServer::new(p, Box::new(move |_, ch| s2.lock().unwrap().extend(ch.iter().map(|c| c.0.clone())))), seen)
    }

    #[test]
    fn abuse_is_refused_with_a_reason_and_changes_nothing() {
        use ParameterValue as V;
        let (s, seen) = server(true);
        let before = s.current();
        let cases: Vec<(&str, V, &str)> = vec![
            ("num_candidates", V::Integer(300_000), "outside"),
            ("num_candidates", V::Integer(2_000_000_000), "outside"),
            ("num_candidates", V::Integer(1), "outside"),
            ("num_candidates", V::Double(64.0), "integer"),
            ("num_candidates", V::String("64".into()), "integer"),
            ("num_candidates", V::NotSet, "unset"),
            ("ddim_steps", V::Integer(-3), "outside"),
            ("eta", V::Double(f64::NAN), "finite"),
            ("eta", V::Double(f64::INFINITY), "finite"),
            ("eta", V::Integer(0), "double"),
            ("selection", V::String("best".into()), "one of"),
            ("selection", V::String(String::new()), "empty"),
            ("weights", V::String("/tmp/other.safetensors".into()), "read-only"),
            ("device", V::String("cuda".into()), "read-only"),
            ("no_such_parameter", V::Integer(1), "not declared"),
            ("safety_lambda", V::Double(10.0), "locked"),
            ("safety_rule", V::Boolean(false), "locked"),
            ("plan_timeout_s", V::Double(5.0), "locked"),
            ("input_timeout_s", V::Double(5.0), "locked"),
        ];
        for (name, v, why) in &cases {
            let r = s.set_parameters(SetParametersRequest { parameter: vec![raw_param(name, v.clone())] });
            assert!(!r.results[0].successful && r.results[0].reason.contains(why), "{name}={v:?}: {:?}", r.results[0]);
            assert!(r.results[0].reason.contains(name), "the reason names the parameter: {:?}", r.results[0]);
        }
        // A batch with one bad member is refused whole, by both services.
        let batch = vec![raw_param("num_candidates", V::Integer(64)), raw_param("ddim_steps", V::Integer(0))];
        let r = s.set_parameters(SetParametersRequest { parameter: batch.clone() });
        assert!(r.results.iter().all(|x| !x.successful) && r.results[0].reason.contains("ddim_steps"), "{r:?}");
        assert!(!s.set_parameters_atomically(SetParametersRequest { parameter: batch }).result.successful);
        assert_eq!(s.current(), before, "nothing changed");
        assert!(seen.lock().unwrap().is_empty(), "no change was applied");
        assert_eq!(s.refused.load(Ordering::Relaxed), cases.len() as u64 + 2);
        // A good batch applies whole.
        let ok = vec![raw_param("num_candidates", V::Integer(64)), raw_param("selection", V::String("medoid".into()))];
        assert!(s.set_parameters(SetParametersRequest { parameter: ok }).results.iter().all(|x| x.successful));
        let p = s.current();
        assert_eq!((p.num_candidates, p.selection.as_str()), (64, "medoid"));
        assert_eq!(*seen.lock().unwrap(), vec!["num_candidates", "selection"]);
    }

    #[test]
    fn reload_parameters_change_only_while_the_node_is_not_active() {
        let (s, seen) = server(true);
        let weights = || vec![("weights".to_string(), ParameterValue::String("/tmp/other.safetensors".into()))];
        let describe = |s: &ParamServer| s.describe_parameters(&DescribeParametersRequest { names: vec!["weights".into(), "sync_slop_s".into()] }).values;
        // Active (the server starts so): refused, read-only, and it says what to do.
        let e = s.set_all(&weights()).unwrap_err().1;
        assert!(e.contains("while the node is active") && e.contains("configure"), "{e}");
        assert!(describe(&s)[0].read_only && describe(&s)[0].additional_constraints.contains("reload"));
        // Inactive or unconfigured: taken (for the next configure), and a start-up parameter is still refused.
        s.reload_allowed.store(true, Ordering::Relaxed);
        assert!(s.set_all(&weights()).is_ok());
        assert_eq!(s.current().weights, "/tmp/other.safetensors");
        assert!(!describe(&s)[0].read_only && describe(&s)[1].read_only);
        assert!(s.set_all(&[("sync_slop_s".into(), ParameterValue::Double(0.05))]).unwrap_err().1.contains("read-only"));
        assert_eq!(*seen.lock().unwrap(), vec!["weights"]);
    }

    #[test]
    fn unlocked_safety_parameters_accept_values_in_range() {
        let (s, _) = server(false);
        assert!(s.set_all(&[("safety_lambda".into(), ParameterValue::Double(0.25))]).is_ok());
        assert!(s.set_all(&[("safety_lambda".into(), ParameterValue::Double(-0.1))]).is_err());
        assert_eq!(s.current().safety_lambda, 0.25);
    }

    #[test]
    fn describe_list_and_get_follow_the_contracts() {
        let (s, _) = server(true);
        let d = s.describe_parameters(&DescribeParametersRequest { names: vec!["num_candidates".into(), "safety_lambda".into(), "weights".into(), "selection".into(), "nope".into()] }).values;
        assert_eq!((d[0].integer_range[0].from_value, d[0].integer_range[0].to_value, d[0].read_only), (2, 1024, false));
        assert_eq!((d[1].floating_point_range[0].to_value, d[1].read_only), (100.0, true), "locked safety parameter");
        assert!(d[2].read_only && d[3].additional_constraints.contains("medoid"));
        assert_eq!(d[4].r#type, raw::ParameterType::NOT_SET);
        let all = s.list_parameters(&ListParametersRequest { prefixes: vec![], depth: 0 }).result;
        assert_eq!(all.names.len(), SPECS.len());
        assert!(all.prefixes.contains(&"topics".to_string()) && all.prefixes.contains(&"limits".to_string()));
        let top = s.list_parameters(&ListParametersRequest { prefixes: vec![], depth: 1 }).result;
        assert!(top.names.iter().all(|n| !n.contains('.')) && top.names.contains(&"weights".to_string()));
        let topics = s.list_parameters(&ListParametersRequest { prefixes: vec!["topics".into()], depth: 0 }).result;
        // The seven inputs and the control output, and no other parameter.
        assert_eq!(topics.names.len(), 8);
        assert!(topics.names.iter().all(|n| n.starts_with("topics.")) && topics.names.contains(&"topics.control".to_string()));
        let v = s.get_parameters(&GetParametersRequest { names: vec!["num_candidates".into(), "nope".into()] }).values;
        assert_eq!((v[0].ptype, v[0].int_value, v[1].ptype), (raw::ParameterType::INTEGER, 128, raw::ParameterType::NOT_SET));
    }
}
