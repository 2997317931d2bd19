// Embeds libtorch's lib dir as an rpath in the `auv-train` binary (and its tests), so it runs without
// LD_LIBRARY_PATH. LIBTORCH comes from the environment or .cargo/config.toml.
fn main() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    println!("cargo:rerun-if-env-changed=LIBTORCH_LIB");
    let lib = std::env::var("LIBTORCH_LIB").or_else(|_| std::env::var("LIBTORCH"));
    if let Ok(root) = lib {
        let dir = std::path::Path::new(&root).join("lib");
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", dir.display());
    }
}
