//! What more than one of the command's test files needs.

/// The flags that make a policy server's episodes cheap in a test: 32 px views, 4-row chunks,
/// all 4 executed (70 queries in a 280-step episode).
pub const SMALL_POLICY: [&str; 6] =
    ["--policy-image", "32", "--policy-horizon", "4", "--execute", "4"];

/// An openpi policy server on loopback that answers every observation with `rows` x 7 zeros (an
/// arm that holds still) and counts the observations it was sent.
pub fn still_policy_server(
    rows: usize,
) -> (String, std::sync::Arc<std::sync::atomic::AtomicUsize>) {
    use bas_service::msgpack_numpy as mnp;
    use std::sync::atomic::Ordering;
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("ws://{}", listener.local_addr().unwrap());
    let count = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let seen = count.clone();
    std::thread::spawn(move || {
        for stream in listener.incoming().flatten() {
            let seen = seen.clone();
            std::thread::spawn(move || {
                let mut ws = tungstenite::accept(stream).unwrap();
                let meta = rmpv::Value::Map(vec![]);
                ws.send(tungstenite::Message::Binary(mnp::pack(&meta).into())).unwrap();
                while let Ok(m) = ws.read() {
                    let tungstenite::Message::Binary(b) = m else { continue };
                    let obs = mnp::unpack(&b).unwrap();
                    assert!(mnp::get(&obs, "observation/wrist_image").is_some());
                    seen.fetch_add(1, Ordering::SeqCst);
                    let answer = rmpv::Value::Map(vec![(
                        rmpv::Value::from("actions"),
                        mnp::ndarray_f64(&vec![0.0; rows * 7], &[rows, 7]),
                    )]);
                    if ws.send(tungstenite::Message::Binary(mnp::pack(&answer).into())).is_err() {
                        return;
                    }
                }
            });
        }
    });
    (url, count)
}
