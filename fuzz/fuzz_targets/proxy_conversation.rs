#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| bas_fuzz::proxy_conversation(data));
