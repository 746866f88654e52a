//! ROS 2 services on rustdds directly, answering both request/reply formats that ROS 2's RMWs use on the same
//! `rq/<service>Request` / `rr/<service>Reply` topics and type names:
//! - rmw_fastrtps (and ros2-client's "Enhanced" mapping): the payload is the request; the client's identity travels
//!   as the sample's related sample identity (inline QoS), which the reply carries back;
//! - rmw_cyclonedds: no related sample identity; the payload starts with a request header, the client's 64-bit id
//!   and a sequence number, which the reply payload repeats before the response.
//!
//! Which format a request uses is read off each sample (the related sample identity is there or not), so one server
//! answers both kinds of client; ros2-client's servers speak one mapping each.
use ros2_client::dds::rustdds::{self, no_key, CDRDeserializerAdapter, CDRSerializerAdapter, DomainParticipant, RepresentationIdentifier, SampleIdentity, SequenceNumber, TopicKind};
use serde::{de::DeserializeOwned, Serialize};

/// A sample's payload as it came, with its representation.
#[derive(Debug, Clone)]
pub struct Raw {
    pub bytes: Vec<u8>,
    pub encoding: RepresentationIdentifier,
}

/// A sample kept as bytes rather than decoded: how a type takes a sample's payload and representation.
pub trait FromPayload: Sized + 'static {
    fn from_payload(input: &[u8], encoding: RepresentationIdentifier) -> Self;
}

impl FromPayload for Raw {
    fn from_payload(input: &[u8], encoding: RepresentationIdentifier) -> Self {
        Raw { bytes: input.to_vec(), encoding }
    }
}

/// The rustdds adapter of a [`FromPayload`] type: every CDR sample is taken as it is.
pub struct BytesAdapter<D>(std::marker::PhantomData<fn() -> D>);

/// The services' adapter: requests and replies as [`Raw`] bytes.
pub type RawAdapter = BytesAdapter<Raw>;

const ENCODINGS: [RepresentationIdentifier; 2] = [RepresentationIdentifier::CDR_LE, RepresentationIdentifier::CDR_BE];

impl<D: FromPayload> no_key::DeserializerAdapter<D> for BytesAdapter<D> {
    type Error = std::convert::Infallible;
    type Decoded = D;

    fn supported_encodings() -> &'static [RepresentationIdentifier] {
        &ENCODINGS
    }

    fn transform_decoded(decoded: D) -> D {
        decoded
    }
}

pub struct BytesDecoder<D>(std::marker::PhantomData<fn() -> D>);

impl<D> Clone for BytesDecoder<D> {
    fn clone(&self) -> Self {
        BytesDecoder(std::marker::PhantomData)
    }
}

impl<'de, D: FromPayload> no_key::Decode<'de, D> for BytesDecoder<D> {
    type Error = std::convert::Infallible;

    fn decode_bytes(self, input: &'de [u8], encoding: RepresentationIdentifier) -> Result<D, Self::Error> {
        Ok(D::from_payload(input, encoding))
    }
}

impl<D: FromPayload> no_key::DefaultDecoder<D> for BytesAdapter<D> {
    type Decoder = BytesDecoder<D>;
    const DECODER: BytesDecoder<D> = BytesDecoder(std::marker::PhantomData);
}

impl no_key::SerializerAdapter<Raw> for RawAdapter {
    type Error = std::convert::Infallible;

    fn output_encoding() -> RepresentationIdentifier {
        RepresentationIdentifier::CDR_LE
    }

    fn to_bytes(value: &Raw) -> Result<rustdds::bytes::Bytes, Self::Error> {
        Ok(rustdds::bytes::Bytes::copy_from_slice(&value.bytes))
    }
}

/// rmw_cyclonedds's request header: the client's id and the request's sequence number.
const CYCLONE_HEADER: usize = 16;

/// How a request came, so that its reply goes back the same way.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Format {
    /// The reply carries this related sample identity (the client's reply reader and the request's number).
    Fastdds(SampleIdentity),
    /// The reply payload starts with this header (client id, sequence number).
    Cyclone { client: u64, seq: i64 },
}

#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct ServiceError(String);

fn read_u64(b: &[u8], enc: RepresentationIdentifier) -> u64 {
    let a: [u8; 8] = b[..8].try_into().expect("8 bytes");
    if enc == RepresentationIdentifier::CDR_BE {
        u64::from_be_bytes(a)
    } else {
        u64::from_le_bytes(a)
    }
}

/// Cyclone DDS's RTPS vendor id, the first two bytes of its GUID prefixes: rmw_cyclonedds runs on nothing else.
const CYCLONE_VENDOR: [u8; 2] = [0x01, 0x10];

/// A request sample's format and its decoded request. `related` is the sample's related sample identity and
/// `own` its own identity (writer, sequence number).
///
/// A related sample identity means rmw_fastrtps's format. Without one, a writer from Cyclone DDS means
/// rmw_cyclonedds's header; anything else (ros2-client's clients) sends the bare request and is answered by the
/// request's own identity. Each reading falls back to the other if the payload does not decode, since a bare request
/// read past a 16-byte header can still parse, and the other way round rarely.
pub fn decode_request<Req: DeserializeOwned>(raw: &Raw, related: Option<SampleIdentity>, own: SampleIdentity) -> Result<(Format, Req), ServiceError> {
    let decode = |b: &[u8]| -> Result<Req, ServiceError> { <CDRDeserializerAdapter<Req> as no_key::DeserializerAdapter<Req>>::from_bytes(b, raw.encoding).map_err(|e| ServiceError(format!("{e:?}"))) };
    let cyclone = || -> Result<(Format, Req), ServiceError> {
        if raw.bytes.len() < CYCLONE_HEADER {
            return Err(ServiceError(format!("{} bytes: shorter than rmw_cyclonedds's request header", raw.bytes.len())));
        }
        let (client, seq) = (read_u64(&raw.bytes, raw.encoding), read_u64(&raw.bytes[8..], raw.encoding) as i64);
        Ok((Format::Cyclone { client, seq }, decode(&raw.bytes[CYCLONE_HEADER..])?))
    };
    let bare = || decode(&raw.bytes).map(|req| (Format::Fastdds(own), req));
    match related {
        Some(mut rsi) => {
            // Fast DDS leaves the sequence number of the identity unknown: the request's own number is meant.
            if rsi.sequence_number == SequenceNumber::UNKNOWN {
                rsi.sequence_number = own.sequence_number;
            }
            Ok((Format::Fastdds(rsi), decode(&raw.bytes)?))
        }
        None if own.writer_guid.to_bytes()[..2] == CYCLONE_VENDOR => cyclone().or_else(|e| bare().map_err(|_| e)),
        None => bare().or_else(|e| cyclone().map_err(|_| e)),
    }
}

/// The reply payload for `format` and the related sample identity to write it with.
pub fn encode_reply<Resp: Serialize>(format: Format, resp: &Resp) -> Result<(Raw, Option<SampleIdentity>), ServiceError> {
    let body = <CDRSerializerAdapter<Resp> as no_key::SerializerAdapter<Resp>>::to_bytes(resp).map_err(|e| ServiceError(format!("{e:?}")))?;
    Ok(match format {
        Format::Fastdds(rsi) => (Raw { bytes: body.to_vec(), encoding: RepresentationIdentifier::CDR_LE }, Some(rsi)),
        Format::Cyclone { client, seq } => {
            let mut bytes = Vec::with_capacity(CYCLONE_HEADER + body.len());
            bytes.extend_from_slice(&client.to_le_bytes());
            bytes.extend_from_slice(&seq.to_le_bytes());
            bytes.extend_from_slice(&body);
            (Raw { bytes, encoding: RepresentationIdentifier::CDR_LE }, None)
        }
    })
}

/// A service's request reader and reply writer on `dp`: `rq<fq>/<name>Request` and `rr<fq>/<name>Reply` with
/// ROS 2's type names for `pkg/srv/Ty`.
pub struct RawServer {
    pub requests: no_key::DataReader<Raw, RawAdapter>,
    pub replies: no_key::DataWriter<Raw, RawAdapter>,
}

impl RawServer {
    pub fn new(dp: &DomainParticipant, fq: &str, name: &str, pkg: &str, ty: &str, qos: &rustdds::QosPolicies) -> Result<Self, ServiceError> {
        let err = |e: &dyn std::fmt::Debug| ServiceError(format!("service {fq}/{name}: {e:?}"));
        let fq = fq.trim_end_matches('/');
        let rq = dp.create_topic(format!("rq{fq}/{name}Request"), format!("{pkg}::srv::dds_::{ty}_Request_"), qos, TopicKind::NoKey).map_err(|e| err(&e))?;
        let rr = dp.create_topic(format!("rr{fq}/{name}Reply"), format!("{pkg}::srv::dds_::{ty}_Response_"), qos, TopicKind::NoKey).map_err(|e| err(&e))?;
        let sub = dp.create_subscriber(qos).map_err(|e| err(&e))?;
        let publ = dp.create_publisher(qos).map_err(|e| err(&e))?;
        Ok(Self {
            requests: sub.create_datareader_no_key::<Raw, RawAdapter>(&rq, Some(qos.clone())).map_err(|e| err(&e))?,
            replies: publ.create_datawriter_no_key::<Raw, RawAdapter>(&rr, Some(qos.clone())).map_err(|e| err(&e))?,
        })
    }

}

/// Send `resp` on `replies` back to the client of a request that came in `format`.
pub fn reply<Resp: Serialize>(replies: &no_key::DataWriter<Raw, RawAdapter>, format: Format, resp: &Resp) -> Result<(), ServiceError> {
    let (raw, rsi) = encode_reply(format, resp)?;
    let opts = rustdds::WriteOptionsBuilder::new().source_timestamp(rustdds::Timestamp::now()).related_sample_identity_opt(rsi).build();
    replies.write_with_options(raw, opts).map(|_| ()).map_err(|e| ServiceError(format!("{e:?}")))
}

/// Where a service runs its handler: on the DDS task (a quick answer), or on a blocking thread (a lifecycle
/// transition that loads a model), the reply going out when the handler returns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Handler {
    Inline,
    Blocking,
}

/// Serve `pkg/srv/ty` at `<fq>/<name>` on `dp`'s tokio runtime: each request is decoded in its own format, answered
/// by `answer` and replied to in that format; a request that cannot be decoded goes to `undecodable`.
pub fn spawn_server<Req, Resp>(
    dp: &DomainParticipant,
    (fq, name, pkg, ty): (&str, &str, &str, &str),
    qos: &rustdds::QosPolicies,
    handler: Handler,
    undecodable: impl Fn(&str) + Send + Sync + 'static,
    answer: impl Fn(Req) -> Resp + Send + Sync + 'static,
) -> Result<(), ServiceError>
where
    Req: DeserializeOwned + Send + 'static,
    Resp: Serialize + Send + Sync + 'static,
{
    use futures::StreamExt;
    let RawServer { requests, replies } = RawServer::new(dp, fq, name, pkg, ty, qos)?;
    let (replies, answer) = (std::sync::Arc::new(replies), std::sync::Arc::new(answer));
    let what = format!("{fq}/{name}");
    tokio::spawn(async move {
        let mut st = std::pin::pin!(requests.async_sample_stream());
        while let Some(r) = st.next().await {
            let sample = match r {
                Ok(s) => s,
                Err(e) => {
                    undecodable(&format!("{e:?}"));
                    continue;
                }
            };
            let info = sample.sample_info();
            match decode_request::<Req>(sample.value(), info.related_sample_identity(), info.sample_identity()) {
                Ok((format, req)) => {
                    let (replies, answer, what) = (replies.clone(), answer.clone(), what.clone());
                    let run = move || {
                        if let Err(e) = reply(&replies, format, &answer(req)) {
                            log::warn!("{what} reply: {e}");
                        }
                    };
                    match handler {
                        Handler::Inline => run(),
                        Handler::Blocking => drop(tokio::task::spawn_blocking(run)),
                    }
                }
                Err(e) => undecodable(&e.to_string()),
            }
        }
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use ros2_client::rcl_interfaces::GetParametersRequest;

    fn own() -> SampleIdentity {
        SampleIdentity { writer_guid: rustdds::GUID::from_bytes([7; 16]), sequence_number: SequenceNumber::new(7) }
    }

    fn cyclone_writer() -> SampleIdentity {
        let mut g = [7; 16];
        g[..2].copy_from_slice(&CYCLONE_VENDOR);
        SampleIdentity { writer_guid: rustdds::GUID::from_bytes(g), sequence_number: SequenceNumber::new(3) }
    }

    #[test]
    fn both_request_formats_decode_and_reply_their_own_way() {
        let req = GetParametersRequest { names: vec!["num_candidates".into(), "safety_lambda".into()] };
        let body = <CDRSerializerAdapter<GetParametersRequest> as no_key::SerializerAdapter<GetParametersRequest>>::to_bytes(&req).unwrap().to_vec();
        // rmw_fastrtps: the payload is the request, the identity comes with the sample.
        let rsi = SampleIdentity { writer_guid: own().writer_guid, sequence_number: SequenceNumber::UNKNOWN };
        let (f, got): (Format, GetParametersRequest) = decode_request(&Raw { bytes: body.clone(), encoding: RepresentationIdentifier::CDR_LE }, Some(rsi), own()).unwrap();
        assert_eq!(got.names, req.names);
        assert_eq!(f, Format::Fastdds(SampleIdentity { sequence_number: SequenceNumber::new(7), ..rsi }), "an unknown number becomes the request's own");
        let (raw, back) = encode_reply(f, &got).unwrap();
        assert_eq!((raw.bytes, back), (body.clone(), Some(SampleIdentity { sequence_number: SequenceNumber::new(7), ..rsi })));
        // rmw_cyclonedds: a 16-byte header (client id, sequence number) before the request, repeated in the reply.
        let mut cy = 0x1122_3344_5566_7788u64.to_le_bytes().to_vec();
        cy.extend_from_slice(&42i64.to_le_bytes());
        cy.extend_from_slice(&body);
        let (f, got): (Format, GetParametersRequest) = decode_request(&Raw { bytes: cy.clone(), encoding: RepresentationIdentifier::CDR_LE }, None, cyclone_writer()).unwrap();
        assert_eq!((f, got.names.clone()), (Format::Cyclone { client: 0x1122_3344_5566_7788, seq: 42 }, req.names.clone()));
        let (raw, back) = encode_reply(f, &got).unwrap();
        assert_eq!((raw.bytes, back), (cy.clone(), None), "the reply repeats the header before the response");
        // The same from another vendor: the bare reading fails on the header, so the header is read.
        let (f, _): (Format, GetParametersRequest) = decode_request(&Raw { bytes: cy.clone(), encoding: RepresentationIdentifier::CDR_LE }, None, own()).unwrap();
        assert_eq!(f, Format::Cyclone { client: 0x1122_3344_5566_7788, seq: 42 });
        // Neither convention (ros2-client's clients): answered by the request's own identity. Garbage is an error,
        // not a panic.
        let (f, _): (Format, GetParametersRequest) = decode_request(&Raw { bytes: body, encoding: RepresentationIdentifier::CDR_LE }, None, own()).unwrap();
        assert_eq!(f, Format::Fastdds(own()));
        assert!(decode_request::<GetParametersRequest>(&Raw { bytes: vec![0xff; 20], encoding: RepresentationIdentifier::CDR_LE }, None, own()).is_err());
        assert!(decode_request::<GetParametersRequest>(&Raw { bytes: vec![1, 2], encoding: RepresentationIdentifier::CDR_LE }, None, own()).is_err());
    }
}
