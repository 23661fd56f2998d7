<!-- An exported neural BTF in a Mitsuba 3 scene (docs/mitsuba.md): a sphere and a floor in the
     material under a sky of constant radiance and a point light. Load it after
     neural_btf.mitsuba.register(), e.g.
         mi.load_file("scenes/neural_btf_example.xml", export="build/default/leather/export")
     Parameters: export (the folder make export wrote), spp, width, height, tile_scale
     (periods per unit of uv on the floor), synthesis (true: U synthesized, no repetition). -->
<scene version="3.0.0">
    <default name="export" value="build/default/leather/export"/>
    <default name="spp" value="64"/>
    <default name="width" value="320"/>
    <default name="height" value="240"/>
    <default name="tile_scale" value="6"/>
    <default name="synthesis" value="true"/>

    <integrator type="path">
        <integer name="max_depth" value="3"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="40"/>
        <transform name="to_world">
            <lookat origin="0, -4, 2.2" target="0, 0, 0.5" up="0, 0, 1"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$width"/>
            <integer name="height" value="$height"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <!-- The material: local frame x along dp/du, y along dp/dv, z the shading normal. -->
    <bsdf type="neural_btf" id="floor_material">
        <string name="export" value="$export"/>
        <float name="tile_scale" value="$tile_scale"/>
        <boolean name="synthesis" value="$synthesis"/>
    </bsdf>
    <!-- A sphere's u runs once around it and its v from pole to pole: v's scale is half u's. -->
    <bsdf type="neural_btf" id="sphere_material">
        <string name="export" value="$export"/>
        <float name="tile_scale" value="4"/>
        <float name="tile_scale_v" value="2"/>
    </bsdf>

    <shape type="rectangle">
        <transform name="to_world">
            <scale x="3" y="3"/>
        </transform>
        <ref id="floor_material"/>
    </shape>
    <shape type="sphere">
        <point name="center" x="0" y="0" z="0.6"/>
        <float name="radius" value="0.6"/>
        <ref id="sphere_material"/>
    </shape>

    <emitter type="constant">
        <rgb name="radiance" value="0.35, 0.4, 0.5"/>
    </emitter>
    <emitter type="point">
        <point name="position" x="-2" y="-2.5" z="3.5"/>
        <rgb name="intensity" value="25, 24, 22"/>
    </emitter>
</scene>
