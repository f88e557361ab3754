//! The authenticated cluster setup (`core::cluster`): processes are threads here, each calling
//! `connect_sockets` as a process of a real cluster would, on loopback ports.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::thread;
use std::time::{Duration, Instant};

use wksp_operators::core::cluster::{ClusterAuth, MAGIC, connect_sockets};

/// Loopback addresses on ports that were free a moment ago.
fn addresses(n: usize) -> Vec<String> {
    let listeners: Vec<TcpListener> = (0..n).map(|_| TcpListener::bind("127.0.0.1:0").unwrap()).collect();
    listeners.iter().map(|l| l.local_addr().unwrap().to_string()).collect()
}

fn auth(secret: Option<&str>, connect_s: f64) -> ClusterAuth {
    ClusterAuth {
        secret: secret.map(|s| s.as_bytes().to_vec()),
        connect_timeout: Duration::from_secs_f64(connect_s),
        handshake_timeout: Duration::from_millis(300),
    }
}

/// Connects to `address` once it listens.
fn dial(address: &str) -> TcpStream {
    let start = Instant::now();
    loop {
        if let Ok(s) = TcpStream::connect(address) {
            return s;
        }
        assert!(start.elapsed() < Duration::from_secs(5), "{address} never listened");
        thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn peers_with_the_secret_connect_after_a_port_scan_a_stray_and_a_silent_connection_are_refused() {
    let addrs = addresses(3);
    let zero = {
        let addrs = addrs.clone();
        thread::spawn(move || connect_sockets(0, &addrs, &auth(Some("s3cret"), 20.0)))
    };
    // A port scan: connect and close at once.
    drop(dial(&addrs[0]));
    // A stray client that sends bytes of another protocol.
    let mut stray = dial(&addrs[0]);
    stray.write_all(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
    // A silent connection, held open past the handshake timeout.
    let silent = dial(&addrs[0]);
    // Someone who speaks the protocol's first words but claims to be process 1 without the secret.
    let mut forger = dial(&addrs[0]);
    let mut hello = [0u8; 64];
    forger.read_exact(&mut hello).unwrap();
    let mut forged = MAGIC.to_vec();
    forged.extend_from_slice(&1u64.to_le_bytes());
    forged.extend_from_slice(&[7u8; 64]);
    forger.write_all(&forged).unwrap();
    let mut status = [9u8; 1];
    forger.read_exact(&mut status).unwrap();
    assert_eq!(status[0], 0, "a forged proof is refused");

    let one = {
        let addrs = addrs.clone();
        thread::spawn(move || connect_sockets(1, &addrs, &auth(Some("s3cret"), 20.0)))
    };
    let two = {
        let addrs = addrs.clone();
        thread::spawn(move || connect_sockets(2, &addrs, &auth(Some("s3cret"), 20.0)))
    };
    let zero = zero.join().unwrap().expect("process 0 connects");
    let one = one.join().unwrap().expect("process 1 connects");
    let two = two.join().unwrap().expect("process 2 connects");
    drop((stray, silent));
    assert!(zero[0].is_none() && one[1].is_none() && two[2].is_none());
    // The sockets are the right pairs: bytes from 2 reach 0 and 1 on their slot for 2.
    for (k, to) in [(0, &zero), (1, &one)] {
        let mut from_two = two[k].as_ref().unwrap();
        from_two.write_all(&[k as u8]).unwrap();
        let mut got = [9u8; 1];
        to[2].as_ref().unwrap().read_exact(&mut got).unwrap();
        assert_eq!(got[0], k as u8);
    }
}

#[test]
fn a_real_peer_behind_silent_and_trickling_connections_still_gets_in() {
    let addrs = addresses(2);
    let zero = {
        let addrs = addrs.clone();
        thread::spawn(move || connect_sockets(0, &addrs, &auth(Some("k"), 20.0)))
    };
    // Two silent connections and one that trickles a byte every 100 ms, all ahead of the real
    // peer in the listener's queue: each costs at most the 300 ms handshake timeout.
    let silent: Vec<TcpStream> = (0..2).map(|_| dial(&addrs[0])).collect();
    let mut trickle = dial(&addrs[0]);
    let trickler = thread::spawn(move || {
        for _ in 0..40 {
            if trickle.write_all(b"W").is_err() {
                break;
            }
            thread::sleep(Duration::from_millis(100));
        }
    });
    let started = Instant::now();
    let one = connect_sockets(1, &addrs, &ClusterAuth { handshake_timeout: Duration::from_millis(200), ..auth(Some("k"), 20.0) });
    assert!(one.is_ok(), "{:?}", one.err().map(|e| e.to_string()));
    assert!(zero.join().unwrap().is_ok());
    assert!(started.elapsed() < Duration::from_secs(5), "{:?}", started.elapsed());
    drop(silent);
    trickler.join().unwrap();
}

#[test]
fn a_wrong_secret_is_refused_with_one_line_on_both_sides() {
    let addrs = addresses(2);
    let start = Instant::now();
    let zero = {
        let addrs = addrs.clone();
        thread::spawn(move || connect_sockets(0, &addrs, &auth(Some("right"), 1.5)))
    };
    let one = connect_sockets(1, &addrs, &auth(Some("wrong"), 10.0)).unwrap_err().to_string();
    assert!(one.contains("process 0 at") && one.contains("refused this process") && one.contains("WKSP_CLUSTER_SECRET"), "{one}");
    assert!(!one.contains('\n'), "{one}");
    assert!(start.elapsed() < Duration::from_secs(2), "the dialer stops at once");
    let zero = zero.join().unwrap().unwrap_err().to_string();
    assert!(zero.contains(&addrs[0]) && zero.contains("process 1 did not connect within 1.5 s"), "{zero}");
    assert!(start.elapsed() < Duration::from_secs(5));
}

#[test]
fn a_fake_process_zero_that_cannot_prove_the_secret_is_refused_by_the_dialer() {
    let addrs = addresses(2);
    let fake = TcpListener::bind(&addrs[0]).unwrap();
    let server = thread::spawn(move || {
        let (mut s, _) = fake.accept().unwrap();
        let mut hello = MAGIC.to_vec();
        hello.extend_from_slice(&[1u8; 32]);
        hello.extend_from_slice(&0u64.to_le_bytes());
        hello.extend_from_slice(&2u64.to_le_bytes());
        s.write_all(&hello).unwrap();
        let mut reply = [0u8; 88];
        s.read_exact(&mut reply).unwrap();
        // Accepts anything, with a made-up proof.
        s.write_all(&[1u8; 33]).unwrap();
    });
    let err = connect_sockets(1, &addrs, &auth(Some("s"), 5.0)).unwrap_err().to_string();
    assert!(err.contains("failed to prove the cluster secret"), "{err}");
    server.join().unwrap();
}

#[test]
fn a_process_that_is_not_wksp_or_disagrees_on_the_cluster_is_named() {
    let addrs = addresses(2);
    let other = TcpListener::bind(&addrs[0]).unwrap();
    let server = thread::spawn(move || {
        let (mut s, _) = other.accept().unwrap();
        s.write_all(&[b'H'; 64]).unwrap();
    });
    let err = connect_sockets(1, &addrs, &auth(None, 5.0)).unwrap_err().to_string();
    assert!(err.contains("something other than a wksp cluster handshake"), "{err}");
    server.join().unwrap();

    // Process 0 of a 3-process cluster, dialed by process 1 of a 2-process one.
    let mut three = addrs.clone();
    three.push(addresses(1).remove(0));
    let zero = thread::spawn(move || connect_sockets(0, &three, &auth(None, 1.0)));
    let err = connect_sockets(1, &addrs, &auth(None, 5.0)).unwrap_err().to_string();
    assert!(err.contains("says it is process 0 of 3") && err.contains("expects process 0 of 2"), "{err}");
    assert!(zero.join().unwrap().is_err());
}

#[test]
fn a_missing_peer_is_an_error_naming_it_at_the_deadline() {
    let addrs = addresses(2);
    let start = Instant::now();
    let err = connect_sockets(1, &addrs, &auth(None, 1.0)).unwrap_err().to_string();
    assert!(err.contains(&format!("process 0 at {}", addrs[0])) && err.contains("did not answer within 1 s"), "{err}");
    let elapsed = start.elapsed();
    assert!(elapsed >= Duration::from_secs(1) && elapsed < Duration::from_secs(4), "{elapsed:?}");
}

#[test]
fn addresses_off_loopback_need_the_secret() {
    let addrs = vec!["127.0.0.1:1".to_string(), "10.255.255.1:2102".to_string()];
    let err = connect_sockets(0, &addrs, &auth(None, 1.0)).unwrap_err().to_string();
    assert!(err.contains("process 1's address 10.255.255.1:2102 is not a loopback address") && err.contains("WKSP_CLUSTER_SECRET"), "{err}");
    let err = connect_sockets(2, &addrs, &auth(None, 1.0)).unwrap_err().to_string();
    assert!(err.contains("process 2 is not below the cluster's 2 processes"), "{err}");
}
