//! A new GeoPackage's R-trees written whole after its features (`algo::rtree`), not one box
//! per feature by SQLite.
//!
//! The index is made by GDAL while the layers are empty (its virtual table, its entry in
//! `gpkg_extensions` and the triggers that keep it), so the file is what GDAL would make. Then
//! the triggers are taken out and their SQL kept ([`defer`]): GDAL 3.6, which on its own drops
//! and keeps the same triggers after 100 inserts in a transaction and inserts every box at the
//! commit, finds none and keeps no boxes. Once every feature is in, [`fill`] writes the packed
//! tree into the R-tree's three tables and puts the triggers back, in the same transaction as
//! the features: a file is never published with an index that does not hold them all.
//! Files updated in place (a published file's copy) keep their triggers throughout.

use gdal::vector::LayerAccess;
use gdal::Dataset;

use crate::algo::rtree::{pack, Entry, Packed};
use crate::error::{Error, Result};

/// A layer whose R-tree is filled at the end, and the triggers to put back then.
pub struct IndexLater {
    layer: &'static str,
    geom: String,
    rtree: String,
    triggers: Vec<String>,
}

impl IndexLater {
    pub fn layer(&self) -> &'static str {
        self.layer
    }
}

fn gdal_err(what: &'static str) -> impl Fn(gdal::errors::GdalError) -> Error {
    move |e| Error::gdal(what.to_string(), e)
}

/// The first column of every row `query` returns, as text.
fn column(ds: &Dataset, query: String) -> Result<Vec<String>> {
    let Some(mut rows) = ds
        .execute_sql(query, None, gdal::vector::sql::Dialect::DEFAULT)
        .map_err(gdal_err("reading the zones file's schema"))?
    else {
        return Ok(Vec::new());
    };
    Ok(rows
        .features()
        .filter_map(|f| f.field_as_string(0).ok().flatten())
        .collect())
}

fn run(ds: &Dataset, statement: String) -> Result<()> {
    ds.execute_sql(statement, None, gdal::vector::sql::Dialect::DEFAULT)
        .map_err(gdal_err("writing the zones' spatial index"))?;
    Ok(())
}

/// The name of `layer`'s geometry column (GDAL's default, `geom`, if it has none).
pub fn geometry_column(ds: &Dataset, layer: &str) -> Result<String> {
    Ok(ds
        .layer_by_name(layer)
        .map_err(gdal_err("zones layer"))?
        .defn()
        .geom_fields()
        .next()
        .map(|f| f.name())
        .unwrap_or_else(|| "geom".to_string()))
}

/// Takes out the R-tree triggers of each of `layers` (their index just made, empty), keeping
/// their SQL for [`fill`]. A layer whose triggers are not found is left as it is (SQLite
/// then indexes its features one by one).
pub fn defer(ds: &Dataset, layers: &[&'static str]) -> Result<Vec<IndexLater>> {
    let mut later = Vec::new();
    for &layer in layers {
        let geom = geometry_column(ds, layer)?;
        let rtree = format!("rtree_{layer}_{geom}");
        let of = format!(
            "FROM sqlite_master WHERE type = 'trigger' AND tbl_name = '{layer}' \
             AND substr(name, 1, {}) = '{rtree}_'",
            rtree.len() + 1
        );
        let names = column(ds, format!("SELECT name {of} ORDER BY name"))?;
        let triggers = column(ds, format!("SELECT sql {of} ORDER BY name"))?;
        if names.is_empty() || names.len() != triggers.len() {
            continue;
        }
        for name in &names {
            run(ds, format!("DROP TRIGGER \"{name}\""))?;
        }
        later.push(IndexLater {
            layer,
            geom,
            rtree,
            triggers,
        });
    }
    Ok(later)
}

/// How many rows go into one `INSERT`.
const ROWS_PER_INSERT: usize = 2000;

fn insert_rows(ds: &Dataset, table: &str, rows: impl Iterator<Item = String>) -> Result<()> {
    let mut rows = rows.peekable();
    while rows.peek().is_some() {
        let chunk: Vec<String> = rows.by_ref().take(ROWS_PER_INSERT).collect();
        run(
            ds,
            format!("INSERT INTO \"{table}\" VALUES {}", chunk.join(",")),
        )?;
    }
    Ok(())
}

fn hex(bytes: &[u8]) -> String {
    use std::fmt::Write;
    let mut s = String::with_capacity(3 + 2 * bytes.len());
    s.push_str("X'");
    for b in bytes {
        let _ = write!(s, "{b:02X}");
    }
    s.push('\'');
    s
}

/// Fills `later`'s R-tree as the GeoPackage standard's own statement does, one box per
/// feature through SQLite, then puts its triggers back: for a layer with more features than
/// [`MAX_PACKED`], whose boxes are not held in memory.
pub fn fill_by_sqlite(ds: &Dataset, later: &IndexLater) -> Result<()> {
    let (rtree, layer, geom) = (&later.rtree, later.layer, &later.geom);
    run(
        ds,
        format!(
            "INSERT INTO \"{rtree}\" SELECT fid, ST_MinX(\"{geom}\"), ST_MaxX(\"{geom}\"), \
             ST_MinY(\"{geom}\"), ST_MaxY(\"{geom}\") FROM \"{layer}\" \
             WHERE \"{geom}\" NOT NULL AND NOT ST_IsEmpty(\"{geom}\")"
        ),
    )?;
    restore_triggers(ds, later)
}

fn restore_triggers(ds: &Dataset, later: &IndexLater) -> Result<()> {
    for t in &later.triggers {
        run(ds, t.clone())?;
    }
    Ok(())
}

/// The most boxes of one layer held in memory to be packed (24 bytes each, about three
/// copies at once while packing: 72 MB); beyond, [`fill_by_sqlite`].
pub const MAX_PACKED: usize = 1_000_000;

/// Writes `entries` (one per feature of the layer) as `later`'s R-tree, then puts its
/// triggers back. Refused (an internal error, so the transaction and the file with it are not
/// published) when the layer holds another number of features: a tree missing one would hide
/// that zone from every window query.
pub fn fill(ds: &Dataset, later: &IndexLater, entries: Vec<Entry>) -> Result<()> {
    let rtree = &later.rtree;
    let features = column(ds, format!("SELECT count(*) FROM \"{}\"", later.layer))?;
    if features.first().and_then(|n| n.parse::<usize>().ok()) != Some(entries.len()) {
        return Err(Error::Internal(format!(
            "{rtree}: {} boxes for the {} features of {}",
            entries.len(),
            features.first().map_or("?", String::as_str),
            later.layer
        )));
    }
    let size = column(
        ds,
        format!("SELECT length(data) FROM \"{rtree}_node\" WHERE nodeno = 1"),
    )?;
    let size: usize = size
        .first()
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| Error::Internal(format!("{rtree}: no root node to size the tree by")))?;
    let empty = column(ds, format!("SELECT count(*) FROM \"{rtree}_rowid\""))?;
    if empty.first().map(String::as_str) != Some("0") {
        // Another GDAL put boxes in after all: what it holds is not known to be all of
        // them, so SQLite's own fill from the features, from an empty tree.
        log::debug!("{rtree}: boxes inserted while the features were written; filled again");
        run(ds, format!("DELETE FROM \"{rtree}\""))?;
        return fill_by_sqlite(ds, later);
    }
    let Packed {
        nodes,
        rowids,
        parents,
    } = pack(entries, size);
    if let Some((root, blob)) = nodes.first() {
        run(
            ds,
            format!(
                "UPDATE \"{rtree}_node\" SET data = {} WHERE nodeno = {root}",
                hex(blob)
            ),
        )?;
    }
    let others = nodes.iter().skip(1);
    insert_rows(
        ds,
        &format!("{rtree}_node"),
        others.map(|(n, b)| format!("({n},{})", hex(b))),
    )?;
    let pairs = |v: Vec<(i64, i64)>| v.into_iter().map(|(a, b)| format!("({a},{b})"));
    insert_rows(ds, &format!("{rtree}_rowid"), pairs(rowids))?;
    insert_rows(ds, &format!("{rtree}_parent"), pairs(parents))?;
    restore_triggers(ds, later)
}

#[cfg(test)]
mod tests {
    use super::*;
    use gdal::vector::{Geometry, LayerOptions, OGRwkbGeometryType};

    fn one(ds: &Dataset, sql: &str) -> String {
        column(ds, sql.to_string()).unwrap().remove(0)
    }

    /// The R-tree equals one SQLite fills itself from the features, and passes its check.
    fn assert_sqlites_own(ds: &Dataset, what: &str) {
        assert_eq!(
            one(ds, "SELECT rtreecheck('rtree_pts_geom')"),
            "ok",
            "{what}"
        );
        run(
            ds,
            "CREATE VIRTUAL TABLE temp.oracle USING rtree(id, minx, maxx, miny, maxy)".into(),
        )
        .unwrap();
        run(
            ds,
            "INSERT INTO temp.oracle SELECT fid, ST_MinX(geom), ST_MaxX(geom), ST_MinY(geom), \
             ST_MaxY(geom) FROM pts"
                .into(),
        )
        .unwrap();
        for (a, b) in [
            ("rtree_pts_geom", "temp.oracle"),
            ("temp.oracle", "rtree_pts_geom"),
        ] {
            let q = format!("SELECT count(*) FROM (SELECT * FROM {a} EXCEPT SELECT * FROM {b})");
            assert_eq!(one(ds, &q), "0", "{what}: {a} holds what {b} does not");
        }
        run(ds, "DROP TABLE temp.oracle".into()).unwrap();
    }

    #[derive(Clone, Copy, PartialEq)]
    enum Filled {
        Packed,
        BySqlite,
        /// Packed, but boxes (one wrong) were put in the tree while the features went in.
        AfterOthers,
    }

    /// A layer of `n` features, points and boxes at random places, indexed at the end as
    /// `how` says; then SQLite keeps the index through inserts and deletes (the triggers are
    /// back).
    fn indexed_layer(n: usize, how: Filled) {
        let t = tempfile::tempdir().unwrap();
        let path = t.path().join("t.gpkg");
        let driver = gdal::DriverManager::get_driver_by_name("GPKG").unwrap();
        let mut ds = driver.create_vector_only(&path).unwrap();
        ds.create_layer(LayerOptions {
            name: "pts",
            ty: OGRwkbGeometryType::wkbUnknown,
            options: Some(&["SPATIAL_INDEX=NO"]),
            ..Default::default()
        })
        .unwrap();
        run(&ds, "SELECT CreateSpatialIndex('pts', 'geom')".into()).unwrap();
        let triggers = "SELECT count(*) FROM sqlite_master WHERE type = 'trigger'";
        let before = one(&ds, triggers);
        let later = defer(&ds, &["pts"]).unwrap();
        assert_eq!(later.len(), 1);
        let mut seed = n as u64 * 2 + 1;
        let mut rnd = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed % 1_000_000) as f64 / 3.0 - 100_000.0
        };
        let txn = ds.start_transaction().unwrap();
        let mut entries = Vec::new();
        {
            let layer = txn.layer_by_name("pts").unwrap();
            for i in 0..n {
                let (x, y) = (rnd(), rnd());
                let g = if i % 3 == 0 {
                    let (w, h) = (rnd().abs() / 100.0, rnd().abs() / 100.0);
                    Geometry::from_wkt(&format!(
                        "POLYGON (({x} {y}, {} {y}, {} {}, {x} {}, {x} {y}))",
                        x + w,
                        x + w,
                        y + h,
                        y + h
                    ))
                    .unwrap()
                } else {
                    Geometry::from_wkt(&format!("POINT ({x} {y})")).unwrap()
                };
                let e = g.envelope();
                let mut f = gdal::vector::Feature::new(layer.defn()).unwrap();
                f.set_geometry(g).unwrap();
                f.create(&layer).unwrap();
                let fid = f.fid().unwrap() as i64;
                entries.push(Entry::new(fid, [e.MinX, e.MaxX, e.MinY, e.MaxY]));
            }
        }
        let empty = "SELECT count(*) FROM rtree_pts_geom";
        assert_eq!(one(&txn, empty), "0", "nothing indexed while written");
        if how == Filled::AfterOthers {
            let wrong = "INSERT INTO rtree_pts_geom VALUES (1, -1e9, -1e9, -1e9, -1e9)";
            run(&txn, wrong.into()).unwrap();
        }
        if let Some(last) = entries.pop() {
            // One box short: refused, whatever it would have packed.
            assert!(
                fill(&txn, &later[0], entries.clone()).is_err(),
                "{n} features, one box short"
            );
            entries.push(last);
        }
        match how {
            Filled::BySqlite => fill_by_sqlite(&txn, &later[0]).unwrap(),
            _ => fill(&txn, &later[0], entries).unwrap(),
        }
        txn.commit().unwrap();
        assert_eq!(one(&ds, triggers), before, "the triggers are back");
        assert_sqlites_own(&ds, &format!("{n} filled"));
        // Kept by SQLite from here: a third deleted (nodes merge), some inserted.
        run(&ds, "DELETE FROM pts WHERE fid % 3 = 1".into()).unwrap();
        let layer = ds.layer_by_name("pts").unwrap();
        for _ in 0..n / 10 + 1 {
            let mut f = gdal::vector::Feature::new(layer.defn()).unwrap();
            let p = Geometry::from_wkt(&format!("POINT ({} {})", rnd(), rnd())).unwrap();
            f.set_geometry(p).unwrap();
            f.create(&layer).unwrap();
        }
        assert_sqlites_own(&ds, &format!("{n} then edited"));
    }

    #[test]
    fn packed_r_trees_are_sqlites_own_and_stay_maintainable() {
        for n in [0, 1, 51, 52, 700, 2700, 6000] {
            indexed_layer(n, Filled::Packed);
        }
        indexed_layer(700, Filled::BySqlite);
        indexed_layer(700, Filled::AfterOthers);
    }
}
