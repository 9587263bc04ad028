use cobev_data::classes::{ClassMap, PRESETS};

#[derive(clap::Args)]
pub struct Args {
    /// A preset name or a JSON class-map file; all presets when omitted.
    map: Option<String>,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let maps = match a.map {
        Some(spec) => vec![ClassMap::load(&spec)?],
        None => PRESETS.iter().filter_map(|p| ClassMap::preset(p)).collect(),
    };
    for m in maps {
        println!("{}:", m.name);
        for target in m.targets() {
            let raws: Vec<&str> = m
                .map
                .iter()
                .filter(|(_, t)| t.as_str() == target)
                .map(|(r, _)| r.as_str())
                .collect();
            println!("  {target:<14} <- {}", raws.join(", "));
        }
    }
    Ok(())
}
